"""Benchmark task names: `metaworld/<task>-v3` (50) and `adroit/<task>` (4), with close-match errors."""

from __future__ import annotations

import difflib
from typing import Literal

import metaworld

METAWORLD_TASKS: tuple[str, ...] = tuple(sorted(metaworld.ALL_V3_ENVIRONMENTS))
ADROIT_TASKS: tuple[str, ...] = ("door", "hammer", "pen", "relocate")
SUITES: tuple[str, ...] = ("metaworld", "adroit")


def list_tasks() -> list[str]:
    """All task names `make_env` accepts, MetaWorld first."""
    return [f"metaworld/{t}" for t in METAWORLD_TASKS] + [f"adroit/{t}" for t in ADROIT_TASKS]


def parse_task(task: str) -> tuple[str, str]:
    """Split `suite/name` into (suite, name); unknown names raise a ValueError listing close matches."""
    known = list_tasks()
    if task in known:
        suite, name = task.split("/", 1)
        return suite, name
    # Accept a bare MetaWorld/Adroit name only to suggest the full one.
    candidates = difflib.get_close_matches(task, known, n=5, cutoff=0.5)
    candidates += [t for t in known if t.split("/", 1)[1] == task and t not in candidates]
    hint = f" Did you mean: {', '.join(candidates)}?" if candidates else ""
    raise ValueError(
        f"Unknown task {task!r}.{hint} Task names look like 'metaworld/reach-v3' or 'adroit/door'; "
        f"see envs.list_tasks() for all {len(known)}."
    )


def success_mode(task: str) -> Literal["any", "final"]:
    """How an episode's success is judged: MetaWorld at any step, Adroit at the final step (docs/architecture.md "Environments")."""
    suite, _ = parse_task(task)
    return "any" if suite == "metaworld" else "final"

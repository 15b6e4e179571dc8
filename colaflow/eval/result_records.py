"""The result records the docs cite: one JSON line per run (or per transcribed aggregate) in
``benchmarks/results/<NN>-<study>.jsonl``, one file per study.

``recipes/report.py`` adds the records of finished sweeps and renders docs/results.md from them;
``benchmarks/benchmark_latency.py --add-records`` adds its timings. Both read and append through here, so a
record's required keys and a study's file are decided in one place.
"""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from colaflow.config_tree import flatten, under
from colaflow.eval.sweep import IGNORED_KEYS

RUN_KEYS = ("kind", "study", "method", "variant", "executor", "task", "seed", "success", "budget", "code", "command",
            "source", "config_hash")
AGGREGATE_KEYS = ("kind", "scope", "study", "method", "variant", "executor", "seeds", "budget", "code", "command",
                  "source", "config_hash")
HASH_IGNORED = frozenset(IGNORED_KEYS | {"task", "seed", "data.dir", "eval.num_envs", "eval.progress", "hydra"})
"""Config keys left out of a record's config hash: where a run was written or how it was scheduled, and the
task and seed, which the record names itself."""


def load_records(folder: Path) -> list[dict[str, Any]]:
    """Every record of ``folder/*.jsonl`` in file and line order, each checked for the keys of its kind."""
    records = []
    for path in sorted(Path(folder).glob("*.jsonl")):
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                r = json.loads(line)
            except json.JSONDecodeError as e:
                raise SystemExit(f"{path.name}:{i} is not a JSON record ({e}); fix or delete that line") from None
            need = {"run": RUN_KEYS, "aggregate": AGGREGATE_KEYS}.get(r.get("kind"))
            if need is None:
                raise SystemExit(f"{path.name}:{i}: kind must be 'run' or 'aggregate', not {r.get('kind')!r}")
            if missing := [k for k in need if k not in r]:
                raise SystemExit(f"{path.name}:{i} lacks {', '.join(missing)}; a {r['kind']} record needs {', '.join(need)}")
            records.append({**r, "file": path.name})
    return records


def study_file(folder: Path, study: str, records: Sequence[Mapping[str, Any]]) -> Path:
    """The study's records file, or a new one numbered after the last."""
    if existing := next((r["file"] for r in records if r["study"] == study), None):
        return folder / existing
    numbers = [int(m.group(1)) for p in folder.glob("*.jsonl") if (m := re.match(r"(\d+)-", p.name))]
    slug = re.sub(r"[^a-z0-9]+", "-", study.lower()).strip("-")[:48].rstrip("-")
    return folder / f"{max(numbers, default=0) + 1:02d}-{slug}.jsonl"


def append_records(folder: Path, study: str, new: Sequence[Mapping[str, Any]],
                   records: Sequence[Mapping[str, Any]] | None = None) -> Path:
    """Append ``new`` (records of ``study``, each with the keys of its kind) to the study's file; returns it.
    ``records``: the folder's records when the caller has read them already (``load_records``)."""
    if not study.strip():
        raise SystemExit("a record needs its study's name (its heading in docs/results.md)")
    for r in new:
        need = {"run": RUN_KEYS, "aggregate": AGGREGATE_KEYS}[r["kind"]]
        if missing := [k for k in need if k not in r]:
            raise ValueError(f"a {r['kind']} record lacks {', '.join(missing)}")
    folder.mkdir(parents=True, exist_ok=True)
    path = study_file(folder, study, load_records(folder) if records is None else records)
    with path.open("a") as out:
        for r in new:
            out.write(json.dumps(dict(r), sort_keys=True, ensure_ascii=False) + "\n")
    return path


def config_hash(config: Mapping[str, Any]) -> str:
    """12 hex digits of the run's settings that change results (``HASH_IGNORED`` left out)."""
    flat = {k: v for k, v in flatten(config).items() if not under(k, HASH_IGNORED)}
    return hashlib.sha1(json.dumps(flat, sort_keys=True, default=str).encode()).hexdigest()[:12]


def git_head(root: Path, fix: str) -> str:
    """The short commit of the repository at ``root``, the records' code version; without one, one line that
    says ``fix`` (what to pass instead)."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        raise SystemExit(f"no git commit to record as the code version here; {fix}") from None

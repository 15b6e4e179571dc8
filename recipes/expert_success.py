"""Measure the experts' success rates and write them into docs/experts.md.

    python recipes/expert_success.py --suite metaworld --episodes 50
    python recipes/expert_success.py --suite longhorizon --episodes 50   # `## Long horizon`
    (Adroit: python recipes/adroit_expert_success.py, which writes the `## Adroit` section)

Each task runs `--episodes` episodes seeded `seed0, seed0+1, ...` in a state-only env (nothing is
rendered; the experts read the raw state) with the task's default episode length
(`envs.default_episode_len`: 200 steps, 750 for the long-horizon task) unless `--episode-len` says otherwise; success is judged by `envs.success_mode(task)` (MetaWorld: at any
step, and the episode ends there; Adroit: at the final step). The suite's section of the doc
(`## MetaWorld` or `## Adroit`) is replaced; other sections are kept.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import torch

import envs
from colaflow import keys
from colaflow.data.collect import success_from_flags
from envs.config import EnvConfig
from envs.experts.success_doc import TITLES, write_section


def measure_task(task: str, episodes: int, episode_len: int, seed0: int) -> dict:
    """Success rate and episode lengths of `task`'s expert over seeded episodes."""
    env = envs.make_env(task, config=EnvConfig.state_only(episode_len=episode_len))
    expert = envs.make_expert(task, env)
    mode = envs.success_mode(task)
    successes, steps = [], []
    t0 = time.perf_counter()
    try:
        for seed in range(seed0, seed0 + episodes):
            env.set_seed(seed)
            with torch.no_grad():
                td = env.rollout(episode_len, policy=expert)
            flags = td["next", keys.SUCCESS].reshape(-1)
            ok = success_from_flags(flags, mode)
            successes.append(ok)
            steps.append(int(td.shape[0]))
    finally:
        env.close()
    n_ok = sum(successes)
    ok_steps = [s for s, ok in zip(steps, successes, strict=True) if ok]
    return {
        "task": task,
        "episodes": episodes,
        "successes": n_ok,
        "success_rate": n_ok / episodes,
        "mean_steps_success": sum(ok_steps) / len(ok_steps) if ok_steps else None,
        "failed_seeds": [seed0 + i for i, ok in enumerate(successes) if not ok],
        "seconds": time.perf_counter() - t0,
    }


def section(suite: str, rows: list[dict], command: str, episode_len: int, seed0: int) -> str:
    """Markdown section `## <Suite>` with the table and how it was measured."""
    n = rows[0]["episodes"] if rows else 0
    mean = sum(r["success_rate"] for r in rows) / max(len(rows), 1)
    judged = "at the final step" if suite == "adroit" else "at any step (the episode ends at success)"
    lines = [
        f"## {TITLES[suite]}",
        "",
        f"Expert success over {n} seeded episodes per task (seeds {seed0}..{seed0 + n - 1}), episode length "
        f"{episode_len} steps (`envs.default_episode_len`, the task default), success judged {judged}, state-only env.",
        f"Measured with `{command}`.",
        "",
        f"Mean success over {len(rows)} tasks: **{100 * mean:.1f}%**.",
        "",
        "| task | success | rate | mean steps (successes) | failed seeds |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        steps = "-" if r["mean_steps_success"] is None else f"{r['mean_steps_success']:.0f}"
        failed = ", ".join(map(str, r["failed_seeds"][:10])) + (" ..." if len(r["failed_seeds"]) > 10 else "")
        lines.append(
            f"| `{r['task']}` | {r['successes']}/{r['episodes']} | {100 * r['success_rate']:.0f}% | {steps} | {failed} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--suite", choices=["metaworld", "longhorizon"], default="metaworld",
                        help="Adroit rows come from recipes/adroit_expert_success.py")
    parser.add_argument("--tasks", nargs="*", help="subset of the suite's tasks (default: all)")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--episode-len", type=int, default=None, help="default: the task's own")
    parser.add_argument("--seed0", type=int, default=0)
    parser.add_argument("--doc", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "experts.md")
    parser.add_argument("--json", type=Path, help="also write the per-task numbers here")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    tasks = args.tasks or [t for t in envs.list_tasks() if t.startswith(f"{args.suite}/")]
    for t in tasks:
        if envs.parse_task(t)[0] != args.suite:
            raise ValueError(f"{t} is not a {args.suite} task")
    episode_len = args.episode_len or envs.default_episode_len(tasks[0])
    command = "python recipes/expert_success.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    rows = []
    for task in tasks:
        row = measure_task(task, args.episodes, episode_len, args.seed0)
        rows.append(row)
        print(f"{task:40s} {row['successes']:3d}/{row['episodes']}  ({row['seconds']:.0f} s)", flush=True)
    write_section(args.doc, args.suite, section(args.suite, rows, command.strip(), episode_len, args.seed0), rows,
                  args.json)


if __name__ == "__main__":
    main()

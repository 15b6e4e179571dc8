"""Measure the experts' success rates and write them into docs/experts.md.

    python recipes/expert_success.py --suite metaworld --episodes 50
    python recipes/expert_success.py --suite longhorizon --episodes 50   # `## Long horizon`
    (Adroit: python recipes/adroit_expert_success.py, which writes the `## Adroit` section)
    python recipes/expert_success.py --tasks metaworld/assembly-v3 --action-noise 0.1   # disturbed collection

With ``--action-noise STD`` the expert acts through ``DisturbedExpert`` (the disturbed demonstrations of
``data.action_noise``: noise of that std in half-box units, held ``--noise-hold`` steps), and the rows go to
a section of their own (`## MetaWorld, action noise STD held H steps`): how many attempts a disturbed
collection needs per kept demonstration.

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
from colaflow.data.disturb import DisturbedExpert, disturb
from envs.config import EnvConfig
from envs.experts.success_doc import TITLES, write_section


def measure_task(task: str, episodes: int, episode_len: int, seed0: int, noise: tuple[float, int] = (0.0, 8)) -> dict:
    """Success rate and episode lengths of `task`'s expert over seeded episodes (``noise``: std and hold of
    the disturbance it acts through; std 0: none)."""
    env = envs.make_env(task, config=EnvConfig.state_only(episode_len=episode_len))
    expert = disturb(envs.make_expert(task, env), env.action_spec, *noise)
    mode = envs.success_mode(task)
    successes, steps = [], []
    t0 = time.perf_counter()
    try:
        for seed in range(seed0, seed0 + episodes):
            env.set_seed(seed)
            if isinstance(expert, DisturbedExpert):
                expert.reset(seed)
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


def section_title(suite: str, noise: tuple[float, int]) -> str:
    """The doc section of a suite's rows: `<Suite>`, or `<Suite>, action noise STD held H steps`."""
    return TITLES[suite] + (f", action noise {noise[0]:g} held {noise[1]} steps" if noise[0] > 0 else "")


def section(suite: str, rows: list[dict], command: str, episode_len: int, seed0: int,
            noise: tuple[float, int] = (0.0, 8)) -> str:
    """Markdown section `## <title>` with the table and how it was measured."""
    n = rows[0]["episodes"] if rows else 0
    mean = sum(r["success_rate"] for r in rows) / max(len(rows), 1)
    judged = "at the final step" if suite == "adroit" else "at any step (the episode ends at success)"
    lines = [
        f"## {section_title(suite, noise)}",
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
    parser.add_argument("--action-noise", type=float, default=0.0, help="std of a held disturbance (0: none)")
    parser.add_argument("--noise-hold", type=int, default=8, help="steps each disturbance is held")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    tasks = args.tasks or [t for t in envs.list_tasks() if t.startswith(f"{args.suite}/")]
    for t in tasks:
        if envs.parse_task(t)[0] != args.suite:
            raise ValueError(f"{t} is not a {args.suite} task")
    episode_len = args.episode_len or envs.default_episode_len(tasks[0])
    command = "python recipes/expert_success.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    if args.action_noise < 0 or args.noise_hold < 1:
        raise SystemExit(f"--action-noise {args.action_noise} must be >= 0 and --noise-hold {args.noise_hold} >= 1")
    noise = (args.action_noise, args.noise_hold)
    rows = []
    for task in tasks:
        row = measure_task(task, args.episodes, episode_len, args.seed0, noise)
        rows.append(row)
        print(f"{task:40s} {row['successes']:3d}/{row['episodes']}  ({row['seconds']:.0f} s)", flush=True)
    write_section(args.doc, section_title(args.suite, noise),
                  section(args.suite, rows, command.strip(), episode_len, args.seed0, noise), rows, args.json)


if __name__ == "__main__":
    main()

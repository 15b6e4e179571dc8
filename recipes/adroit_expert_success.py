"""Measure the Adroit heuristic experts' success and write it into docs/experts.md (`## Adroit`).

    python recipes/adroit_expert_success.py --episodes 50

Each task runs the raw gymnasium env ``AdroitHand<Task>-v1`` (its own 200-step limit) for episodes
``reset(seed=s)``, s = seed0 .. seed0+episodes-1, driven by ``envs.experts.adroit.make_adroit_expert``.
Success is the env's ``info["success"]`` at the final step (docs/architecture.md "Environments"); the fraction of episodes that
were successful at any step is reported beside it. Only the doc's `## Adroit` section is replaced.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import gymnasium as gym
import gymnasium_robotics
from expert_success import update_doc  # sibling recipe: one writer of docs/experts.md sections

from envs.experts.adroit import TASKS, make_adroit_expert

gym.register_envs(gymnasium_robotics)

GYM_IDS = {"door": "AdroitHandDoor-v1", "hammer": "AdroitHandHammer-v1",
           "relocate": "AdroitHandRelocate-v1", "pen": "AdroitHandPen-v1"}
DOC = Path(__file__).resolve().parents[1] / "docs" / "experts.md"


def run_episode(env: gym.Env, expert, seed: int) -> tuple[bool, int | None, int]:
    """(success at the final step, first successful step or None, episode length) of one episode."""
    obs, _ = env.reset(seed=seed)
    expert.reset()
    first, t, done = None, 0, False
    while not done:
        obs, _, terminated, truncated, info = env.step(expert(obs))
        t += 1
        if info["success"] and first is None:
            first = t
        done = terminated or truncated
    return bool(info["success"]), first, t


def measure_task(task: str, episodes: int, seed0: int) -> dict:
    """Final-step and any-step success of ``task``'s expert over seeded episodes."""
    env = gym.make(GYM_IDS[task])
    expert = make_adroit_expert(task, env)
    final, first_steps, failed = 0, [], []
    t0 = time.perf_counter()
    try:
        for seed in range(seed0, seed0 + episodes):
            ok, first, _ = run_episode(env, expert, seed)
            final += ok
            if first is not None:
                first_steps.append(first)
            if not ok:
                failed.append(seed)
    finally:
        env.close()
    return {
        "task": task, "gym_id": GYM_IDS[task], "episodes": episodes,
        "final_successes": final, "any_successes": len(first_steps),
        "mean_first_success_step": sum(first_steps) / len(first_steps) if first_steps else None,
        "failed_seeds": failed, "seconds_per_episode": (time.perf_counter() - t0) / episodes,
    }


def section(rows: list[dict], command: str, seed0: int) -> str:
    """The `## Adroit` markdown section: a table of the rows and how they were measured."""
    n = rows[0]["episodes"]
    lines = [
        "## Adroit",
        "",
        "Heuristic experts of `envs/experts/adroit.py` (privileged simulator state) on the raw gymnasium envs "
        f"(gymnasium-robotics {gymnasium_robotics.__version__}), {n} episodes per task with `reset(seed=s)`, "
        f"s = {seed0}..{seed0 + n - 1}, episode limit 200 steps (the env's own). Success = the env's "
        "`success` flag at the final step; 'any step' = successful at some step of the episode.",
        f"Measured with `{command}`.",
        "",
        "| task | env | success (final step) | success (any step) | mean first success step "
        "| failed seeds (final) | s / episode |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        first = "-" if r["mean_first_success_step"] is None else f"{r['mean_first_success_step']:.0f}"
        failed = ", ".join(map(str, r["failed_seeds"][:10])) + (" ..." if len(r["failed_seeds"]) > 10 else "")
        lines.append(
            f"| {r['task']} | `{r['gym_id']}` | {r['final_successes']}/{n} ({100 * r['final_successes'] / n:.0f}%) "
            f"| {r['any_successes']}/{n} ({100 * r['any_successes'] / n:.0f}%) | {first} | {failed} "
            f"| {r['seconds_per_episode']:.2f} |"
        )
    lines += [
        "",
        "How they work: door grips the lever, rolls the arm to turn the latch, pulls the door along its arc "
        "and lets go at 0.4 rad so that it swings fully open; hammer grasps the handle, turns the face towards "
        "the nail and strikes along the nail's axis until it is flush; relocate grasps the ball from above and "
        "moves the palm until the ball sits on the target; pen holds, every 25 steps, the posture from a fixed "
        "random library that a 25-step lookahead on a scratch copy of the simulator rates best (no scripted "
        "finger gait reorients the pen).",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="*", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed0", type=int, default=0)
    parser.add_argument("--doc", type=Path, default=DOC)
    parser.add_argument("--json", type=Path, help="also write the per-task numbers here")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")

    command = "python recipes/adroit_expert_success.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    rows = []
    for task in args.tasks:
        row = measure_task(task, args.episodes, args.seed0)
        rows.append(row)
        print(f"{task:9s} final {row['final_successes']}/{row['episodes']}  any {row['any_successes']}/"
              f"{row['episodes']}  ({row['seconds_per_episode']:.2f} s/episode)", flush=True)
    update_doc(args.doc, "adroit", section(rows, command.strip(), args.seed0))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))
    print(f"wrote {args.doc}")


if __name__ == "__main__":
    main()

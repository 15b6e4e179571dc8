"""Measure the Adroit experts' success and write it into docs/experts.md (`## Adroit`).

    python recipes/adroit_expert_success.py --episodes 50
    python recipes/adroit_expert_success.py --tasks pen --episodes 50 --workers 2

Each task runs the raw gymnasium env ``AdroitHand<Task>-v1`` (its own 200-step limit) for episodes
``reset(seed=s)``, s = seed0 .. seed0+episodes-1, driven by ``envs.experts.adroit.make_adroit_expert``.
Success is the env's ``info["success"]`` at the final step (docs/architecture.md
"Environments"); the fraction of episodes
that were successful at any step is reported beside it, with the wall-clock and CPU seconds per episode
(the time one demonstration costs to collect). ``--workers`` spreads the seeds over processes; the
experts restart deterministically at every reset, so the numbers do not depend on it. Only the doc's
`## Adroit` section is replaced, and in it only the rows of the measured tasks: the other tasks' rows
are kept with the command that measured them.
"""

from __future__ import annotations

import argparse
import re
import shlex
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import gymnasium as gym
import gymnasium_robotics

from envs.experts.adroit import TASKS, make_adroit_expert
from envs.experts.success_doc import write_section

gym.register_envs(gymnasium_robotics)

GYM_IDS = {"door": "AdroitHandDoor-v1", "hammer": "AdroitHandHammer-v1",
           "relocate": "AdroitHandRelocate-v1", "pen": "AdroitHandPen-v1"}
DOC = Path(__file__).resolve().parents[1] / "docs" / "experts.md"
HOW = {
    "door": "door grips the lever, rolls the arm to turn the latch, pulls the door along its arc and lets go "
            "at 0.4 rad so that it swings fully open",
    "hammer": "hammer grasps the handle, turns the face towards the nail and strikes along the nail's axis "
              "until it is flush",
    "relocate": "relocate grasps the ball from above and moves the palm until the ball sits on the target",
    "pen": "pen is a sampling-based predictive controller (`PenExpert`): the hand rests until the last 80 "
           "steps, then sequences of one to three held postures are simulated to the final step on a copy of the "
           "simulator state, in ever narrower rounds, and the best aligned, nearest and slowest is executed, "
           "replanned every 5 steps",
}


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


def measure_seeds(task: str, seeds: list[int]) -> list[dict]:
    """One record per seed: final and first success, wall and CPU seconds of the episode."""
    env = gym.make(GYM_IDS[task])
    expert = make_adroit_expert(task, env)
    out = []
    try:
        for seed in seeds:
            wall, cpu = time.perf_counter(), time.process_time()
            ok, first, _ = run_episode(env, expert, seed)
            out.append({"seed": seed, "final": ok, "first": first,
                        "wall": time.perf_counter() - wall, "cpu": time.process_time() - cpu})
            print(f"{task} seed {seed}: final {ok}, first success step {first}, {out[-1]['wall']:.1f} s, "
                  f"{out[-1]['cpu']:.1f} CPU s", flush=True)
    finally:
        env.close()
    return out


def measure_task(task: str, episodes: int, seed0: int, workers: int = 1) -> dict:
    """Final-step and any-step success of ``task``'s expert over seeded episodes."""
    seeds = list(range(seed0, seed0 + episodes))
    if workers <= 1:
        per_seed = measure_seeds(task, seeds)
    else:
        with ProcessPoolExecutor(workers) as pool:
            shards = pool.map(measure_seeds, [task] * workers, [seeds[i::workers] for i in range(workers)])
            per_seed = sorted((r for shard in shards for r in shard), key=lambda r: r["seed"])
    firsts = [r["first"] for r in per_seed if r["first"] is not None]
    return {
        "task": task, "gym_id": GYM_IDS[task], "episodes": episodes, "seed0": seed0,
        "final_successes": sum(r["final"] for r in per_seed), "any_successes": len(firsts),
        "mean_first_success_step": sum(firsts) / len(firsts) if firsts else None,
        "failed_seeds": [r["seed"] for r in per_seed if not r["final"]],
        "seconds_per_episode": sum(r["wall"] for r in per_seed) / episodes,
        "cpu_seconds_per_episode": sum(r["cpu"] for r in per_seed) / episodes,
        "per_seed": per_seed,
    }


def table_row(r: dict) -> str:
    n = r["episodes"]
    first = "-" if r["mean_first_success_step"] is None else f"{r['mean_first_success_step']:.0f}"
    failed = ", ".join(map(str, r["failed_seeds"][:10])) + (" ..." if len(r["failed_seeds"]) > 10 else "")
    return (f"| {r['task']} | `{r['gym_id']}` | {r['seed0']}..{r['seed0'] + n - 1} "
            f"| {r['final_successes']}/{n} ({100 * r['final_successes'] / n:.0f}%) "
            f"| {r['any_successes']}/{n} ({100 * r['any_successes'] / n:.0f}%) | {first} | {failed} "
            f"| {r['seconds_per_episode']:.2f} | {r['cpu_seconds_per_episode']:.2f} |")


def kept_rows(doc: str, measured: set[str]) -> dict[str, tuple[str, str]]:
    """Rows (and their commands) of the doc's current `## Adroit` table for the tasks not measured now."""
    section = re.search(r"^## Adroit\n.*?(?=^## |\Z)", doc, re.S | re.M)
    if section is None:
        return {}
    text = section.group(0)
    commands = {t: c for ts, c in re.findall(r"^- (.+?): `(.+?)`$", text, re.M) for t in ts.split(", ")}
    old = re.search(r"^Measured with `(.+?)`\.$", text, re.M)  # earlier layout: one command for all rows
    kept = {}
    for line in re.findall(r"^\| (?:door|hammer|relocate|pen) \|.*$", text, re.M):
        task = line.split("|")[1].strip()
        command = commands.get(task) or (old.group(1) if old else None)
        if task not in measured and command is not None:
            cells = line.split("|")[1:-1]
            if len(cells) == 7:  # earlier layout: no seed and CPU columns
                seeds = re.search(r"s = (\d+)\.\.(\d+)", text)
                cells = [*cells[:2], f" {seeds.group(1)}..{seeds.group(2)} " if seeds else " - ", *cells[2:], " - "]
            kept[task] = ("|" + "|".join(cells) + "|", command)
    return kept


def section(rows: list[dict], command: str, kept: dict[str, tuple[str, str]]) -> str:
    """The `## Adroit` markdown section: the measured rows, the kept ones, and how each was measured."""
    lines_by_task = {r["task"]: (table_row(r), command) for r in rows} | {
        t: v for t, v in kept.items() if t not in {r["task"] for r in rows}}
    order = [t for t in TASKS if t in lines_by_task]
    by_command: dict[str, list[str]] = {}
    for t in order:
        by_command.setdefault(lines_by_task[t][1], []).append(t)
    lines = [
        "## Adroit",
        "",
        "Experts of `envs/experts/adroit.py` (privileged simulator state) on the raw gymnasium envs "
        f"(gymnasium-robotics {gymnasium_robotics.__version__}), episodes `reset(seed=s)` for the seeds listed, "
        "episode limit 200 steps (the env's own). Success = the env's `success` flag at the final step; "
        "'any step' = successful at some step of the episode. Time per episode (= per demonstration) is "
        "wall-clock on this 2-core machine shared with other jobs, and the process's CPU time, which the "
        "sharing does not inflate.",
        "",
        "| task | env | seeds | success (final step) | success (any step) | mean first success step "
        "| failed seeds (final) | s / episode | CPU s / episode |",
        "|---|---|---|---|---|---|---|---|---|",
        *(lines_by_task[t][0] for t in order),
        "",
        "Measured with:",
        "",
        *(f"- {', '.join(ts)}: `{c}`" for c, ts in by_command.items()),
        "",
        "How they work: " + "; ".join(HOW[t] for t in TASKS) + ".",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="*", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed0", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1, help="processes to spread each task's seeds over")
    parser.add_argument("--doc", type=Path, default=DOC)
    parser.add_argument("--json", type=Path, help="also write the per-task numbers here")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        raise SystemExit(f"--episodes must be >= 1, got {args.episodes}")
    if args.workers < 1:
        raise SystemExit(f"--workers must be >= 1, got {args.workers}")

    command = "python recipes/adroit_expert_success.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    rows = []
    for task in args.tasks:
        row = measure_task(task, args.episodes, args.seed0, args.workers)
        rows.append(row)
        print(f"{task:9s} final {row['final_successes']}/{row['episodes']}  any {row['any_successes']}/"
              f"{row['episodes']}  ({row['seconds_per_episode']:.2f} s, {row['cpu_seconds_per_episode']:.2f} "
              "CPU s per episode)", flush=True)
    kept = kept_rows(args.doc.read_text(), set(args.tasks)) if args.doc.exists() else {}
    write_section(args.doc, "adroit", section(rows, command.strip(), kept), rows, args.json)


if __name__ == "__main__":
    main()

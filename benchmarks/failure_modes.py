"""How a MetaWorld checkpoint's episodes fail: never picked the object up, or picked it up and did not finish.

    python benchmarks/failure_modes.py CHECKPOINT [--episodes 20] [--seed0 0] [--lift 0.02] [--sample-steps 4]
    python benchmarks/failure_modes.py CHECKPOINT --trace 2 --window 40 120     # one episode, step by step
    python benchmarks/failure_modes.py CHECKPOINT --out DIR [--episodes 20]      # classify, write DIR/...
    python benchmarks/failure_modes.py --sweep SWEEP_DIR --out DIR [--episodes 20] [--methods M ..] [--tasks T ..]

Classification (``--out``; ``colaflow.eval.failures``): each seeded episode is one of success, missed approach,
closed too early, never closed / closed too late, dropped, placed wrong, read from MetaWorld's state (hand 0:3,
object 4:7, goal 36:39), the executed gripper command (action 3) and the env's ``grasp_success`` /
``near_object`` info (``envs.read_info``). A run's record goes to ``DIR/<method>/<task>/seed<k>.json`` (its
episodes, their class and evidence, the class counts, the fraction of clipped chunk actions per action dim);
``DIR/failures.md`` and ``DIR/failures.json`` hold the counts per class per method and task over every record
under ``DIR``. ``--sweep`` classifies every finished run of a sweep folder (``<method>/<task>/seed<k>/`` with
``checkpoint/`` and ``results.json``), on the episode seeds of its ``results.json`` (the first ``--episodes``),
and says per run how many successes agree with it; a record already written with the same settings is kept
(rerun the command to resume); runs on tasks that are not MetaWorld's are skipped with a line.

Runs seeded episodes of the checkpoint's task (the evaluation's seeds by default) and reads MetaWorld's
raw state at every step (``observation``: hand 0:3, first object 4:7, goal 36:39). Per episode: success,
how high the object rose, how close the hand came to it, and where it started. The summary splits the
failures into "not lifted" (the object never rose by ``--lift`` metres: a missed grasp) and "lifted"
(grasped, then lost or not brought to the goal), and gives success for the half of the episodes whose
object starts nearest the middle of the starts and for the outer half (a policy that regresses toward
the average demonstration fails on the outer placements first). docs/findings.md reads it.
``--sample-steps N`` samples the latent flow with ``N`` Euler steps instead of the checkpoint's own sampler.
``--trace SEED`` plays that one episode with the task's expert and with the policy and prints, for each step of
``--window``, the hand's and the object's height, the gripper opening and the action (x, y, z, grip): where the
policy's commands part from the expert's.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import torch

HAND, OBJECT, GOAL = slice(0, 3), slice(4, 7), slice(36, 39)
GRIP = 3  # the gripper command in MetaWorld's 4-d action
FIRST_PLACED = 34  # longhorizon/pick-place-3: the first object's placed flag (envs/multi_pick_place.py's state)
LAYOUTS = {"metaworld/": (HAND, OBJECT, GOAL, None), "longhorizon/": (HAND, OBJECT, slice(25, 28), FIRST_PLACED)}
"""Per task family: (hand, object, goal, placed flag or None) in the raw state. The long-horizon task's
classes are those of its first object (on its own pad, ``placed``), the one the task asks for first."""


def state_layout(task: str) -> tuple[slice, slice, slice, int | None]:
    """The raw-state layout the classes read, for a MetaWorld or long-horizon task; another task: one line."""
    for prefix, layout in LAYOUTS.items():
        if task.startswith(prefix):
            return layout
    raise SystemExit(f"task {task!r} has no state layout here (MetaWorld's and the long-horizon task's only); "
                     "pass a checkpoint of one of them")
INFO = ("grasp_success", "near_object")


def rollout(checkpoint: str | None, task: str, seed: int, env_kwargs: dict,
            sample_steps: int | None = None) -> tuple[np.ndarray, np.ndarray, bool]:
    """One seeded episode of the checkpoint's policy (``None``: the task's expert): raw states [T + 1, D],
    actions [T, A] and success. ``sample_steps``: Euler steps of a latent-flow sampler."""
    from torchrl.envs.utils import step_mdp

    import envs
    from colaflow.api import load_policy

    env = envs.make_env(task, seed=seed, **env_kwargs)
    if checkpoint is None:
        policy = envs.make_expert(task, env)
    else:
        euler = {} if sample_steps is None else {"sample_steps": sample_steps, "sampler": "euler"}
        policy = load_policy(checkpoint, env=env, seed=seed, **euler)
    td = env.reset()
    states, actions, success = [td["observation"].numpy().copy()], [], False
    with torch.no_grad():
        while True:
            td = env.step(policy(td))
            nxt = td["next"]
            states.append(nxt["observation"].numpy().copy())
            actions.append(td["action"].numpy().copy())
            success = success or bool(nxt["success"].any())
            if bool(nxt["done"].any()):
                break
            td = step_mdp(td)
    env.close()
    return np.stack(states), np.stack(actions), success


def run_episode(checkpoint: str, task: str, seed: int, env_kwargs: dict, sample_steps: int | None = None) -> dict:
    """One seeded episode; the object's and hand's track read from the raw state."""
    s, _, success = rollout(checkpoint, task, seed, env_kwargs, sample_steps)
    obj, hand = s[:, OBJECT], s[:, HAND]
    return {"seed": seed, "success": success, "lift_cm": 100 * float((obj[:, 2] - obj[0, 2]).max()),
            "closest_cm": 100 * float(np.linalg.norm(obj - hand, axis=-1).min()),
            "object_start": obj[0, :2].tolist(), "final_to_goal_cm": 100 * float(np.linalg.norm(obj[-1] - s[-1, GOAL]))}


def summarize(rows: list[dict], lift_cm: float) -> dict:
    """Failure split and success by how far the object starts from the middle of the starts."""
    starts = np.array([r["object_start"] for r in rows])
    off = np.linalg.norm(starts - starts.mean(0), axis=-1)
    inner = off <= np.median(off)
    ok = np.array([r["success"] for r in rows])
    lifted = np.array([r["lift_cm"] >= lift_cm for r in rows])
    return {"episodes": len(rows), "success": float(ok.mean()), "failed_not_lifted": int((~ok & ~lifted).sum()),
            "failed_lifted": int((~ok & lifted).sum()), "success_inner_half": float(ok[inner].mean()),
            "success_outer_half": float(ok[~inner].mean()),
            "closest_cm_success": float(np.mean([r["closest_cm"] for r in rows if r["success"]] or [np.nan])),
            "closest_cm_failure": float(np.mean([r["closest_cm"] for r in rows if not r["success"]] or [np.nan]))}


def trace(states: np.ndarray, actions: np.ndarray, window: tuple[int, int]) -> list[str]:
    """Step-by-step lines ``t``, hand z, object z, gripper opening, action, over ``window`` (the state after
    each action)."""
    lines = []
    for t in range(max(window[0], 0), min(window[1], len(actions))):
        o, a = states[t + 1], actions[t]
        lines.append(f"t {t:3d}  hand z {o[2]:.3f}  object z {o[6]:.3f}  gripper {o[3]:.2f}  action "
                     + " ".join(f"{v:+.2f}" for v in a))
    return lines


def classify_metaworld(rec: dict, thresholds=None, task: str = "metaworld/") -> dict:
    """The failure class of one ``colaflow.eval.failures.record_episode`` record of a MetaWorld task (or of the
    long-horizon task's first object: ``state_layout``)."""
    from colaflow.eval.failures import GraspThresholds, classify_episode

    hand, obj, goal, placed = state_layout(task)
    s, info = rec["states"], rec["info"]
    if placed is not None:  # its info has no grasp flags: the classes read the hand, object and gripper alone
        success, info = bool((s[1:, placed] > 0).any()), {}
    else:
        success = rec["success"]
    return classify_episode(s[1:, hand], s[1:, obj], rec["actions"][:, GRIP], success,
                            obj_start=s[0, obj], goal=s[-1, goal], grasp=info.get("grasp_success"),
                            near=info.get("near_object"), thresholds=thresholds or GraspThresholds())


def classify_run(checkpoint: str, seeds: list[int], thresholds=None, sample_steps: int | None = None,
                 episode_len: int | None = None) -> dict:
    """Classify the seeded episodes of a MetaWorld checkpoint (the env and executor it was evaluated with;
    ``episode_len`` cuts the episodes short, for a quick look)."""
    import envs
    from colaflow.api import load_policy, policy_env_kwargs
    from colaflow.eval.failures import class_counts, record_episode
    from colaflow.io.checkpoint import read_meta

    task = read_meta(checkpoint)["task"]
    kwargs = {k: v for k, v in policy_env_kwargs(checkpoint).items() if k != "task"}
    if episode_len is not None:
        kwargs["episode_len"] = int(episode_len)
    env = envs.read_info(envs.make_env(task, **kwargs), INFO)
    euler = {} if sample_steps is None else {"sample_steps": sample_steps, "sampler": "euler"}
    policy = load_policy(checkpoint, env=env, **euler)
    episodes, clipped, counted = [], None, 0
    for seed in seeds:
        rec = record_episode(env, policy, seed, INFO)
        episodes.append({"seed": int(seed), **classify_metaworld(rec, thresholds, task)})
        if rec["clipped_dims"] is not None:
            clipped = np.add(clipped if clipped is not None else 0, rec["clipped_dims"])
            counted += rec["counted_actions"]
    env.close()
    return {"task": task, "checkpoint": str(checkpoint), "episodes": episodes, "counts": class_counts(episodes),
            "clipped_dims": None if clipped is None else [int(v) for v in clipped], "counted_actions": counted,
            "clipped_fraction": None if clipped is None or not counted else [float(v) / counted for v in clipped]}


def sweep_runs(sweep: Path) -> list[tuple[str, Path]]:
    """(method, run folder) of every finished run of a sweep folder: ``<method>/<task...>/seed<k>/`` holding
    ``checkpoint/`` and ``results.json``."""
    runs = []
    for res in sorted(sweep.glob("*/**/seed*/results.json")):
        run = res.parent
        if (run / "checkpoint").is_dir():
            runs.append((run.relative_to(sweep).parts[0], run))
    return runs


def write_tables(out: Path) -> str:
    """``out/failures.md`` and ``out/failures.json``: counts per class per method and task over every run
    record under ``out``; returns the markdown."""
    from colaflow.eval.failures import class_counts, markdown_table

    records = [json.loads(f.read_text()) for f in sorted(out.glob("*/**/seed*.json"))]
    table = markdown_table(records)
    summary = {}
    for r in records:
        summary.setdefault(r["method"], {}).setdefault(r["task"], []).append(r)
    doc = {m: {t: {"runs": len(rs), "counts": class_counts(e for r in rs for e in r["episodes"])}
               for t, rs in ts.items()} for m, ts in summary.items()}
    (out / "failures.md").write_text(table)
    (out / "failures.json").write_text(json.dumps(doc, indent=1))
    return table


def classify_to(out: Path, method: str, seed_name: str, checkpoint: str, seeds: list[int], settings: dict,
                results_success: dict[int, bool] | None = None, sample_steps: int | None = None) -> dict:
    """Classify one run into ``out/<method>/<task>/<seed_name>.json`` (kept when already written with
    ``settings`` and these seeds)."""
    from colaflow.eval.failures import GraspThresholds
    from colaflow.io.checkpoint import read_meta

    task = read_meta(checkpoint)["task"]
    path = out / method / task / f"{seed_name}.json"
    if path.is_file():
        old = json.loads(path.read_text())
        if old.get("settings") == settings and [e["seed"] for e in old["episodes"]] == seeds:
            return old
    rec = {"method": method, "run": seed_name, "settings": settings,
           **classify_run(checkpoint, seeds, GraspThresholds(**settings["thresholds"]), sample_steps,
                          settings.get("episode_len"))}
    if results_success:
        rec["agrees_with_results"] = sum(results_success.get(e["seed"]) == e["success"] for e in rec["episodes"])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(rec, indent=1))
    tmp.replace(path)
    return rec


def classify_sweep(sweep: Path, out: Path, episodes: int, settings: dict, methods=None, tasks=None,
                   sample_steps: int | None = None) -> str:
    """Classify every finished MetaWorld run of ``sweep`` (see the module docstring); returns the table."""
    from colaflow.io.checkpoint import read_meta

    runs = sweep_runs(sweep)
    if not runs:
        raise SystemExit(f"{sweep}: no finished run (<method>/<task>/seed<k>/ with checkpoint/ and results.json); "
                         "pass the folder a sweep writes its runs into")
    for method, run in runs:
        task = read_meta(run / "checkpoint")["task"]
        if (methods and method not in methods) or (tasks and task not in tasks):
            continue
        if not task.startswith(tuple(LAYOUTS)):
            print(f"{run}: skipped, {task} has no state layout here (MetaWorld's and the long-horizon task's only)")
            continue
        per = json.loads((run / "results.json").read_text()).get("per_episode", [])
        seeds = [int(e["seed"]) for e in per][:episodes] or list(range(episodes))
        rec = classify_to(out, method, run.name, str(run / "checkpoint"), seeds, settings,
                          {int(e["seed"]): bool(e["success"]) for e in per}, sample_steps)
        agree = rec.get("agrees_with_results")
        print(f"{method} {task} {run.name}: {rec['counts']}"
              + (f" (success agrees with results.json on {agree} of {len(seeds)})" if agree is not None else ""),
              flush=True)
    return write_tables(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", nargs="?", help="a MetaWorld checkpoint folder (or --sweep)")
    p.add_argument("--sweep", type=Path, default=None, help="classify every finished run of this sweep folder")
    p.add_argument("--out", type=Path, default=None, help="classify and write the records and tables here")
    p.add_argument("--methods", nargs="*", default=None, help="with --sweep: only these method folders")
    p.add_argument("--tasks", nargs="*", default=None, help="with --sweep: only these tasks")
    p.add_argument("--grasp-dist", type=float, default=0.07, help="metres, hand to object, that count as near")
    p.add_argument("--close", type=float, default=0.3, help="gripper command above which the gripper closes")
    p.add_argument("--episode-len", type=int, default=None, help="cut the classified episodes short (a quick look)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed0", type=int, default=0)
    p.add_argument("--lift", type=float, default=0.02, help="metres the object must rise to count as picked up")
    p.add_argument("--sample-steps", type=int, default=None, help="Euler steps of the latent flow (default: its own)")
    p.add_argument("--trace", type=int, default=None, metavar="SEED", help="print one episode, expert and policy")
    p.add_argument("--window", type=int, nargs=2, default=(0, 200), metavar=("FROM", "TO"), help="steps --trace prints")
    a = p.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    torch.set_num_threads(1)
    from colaflow.api import policy_env_kwargs
    from colaflow.io.checkpoint import read_meta

    settings = {"thresholds": {"grasp_dist": a.grasp_dist, "close_cmd": a.close, "lift": a.lift},
                "sample_steps": a.sample_steps, "episode_len": a.episode_len}
    if (a.sweep is None) == (a.checkpoint is None):
        raise SystemExit("give a CHECKPOINT folder or --sweep SWEEP_DIR (one of them)")
    if a.sweep is not None:
        if a.out is None:
            raise SystemExit("--sweep needs --out DIR: where the per-run records and the tables go")
        print(classify_sweep(a.sweep, a.out, a.episodes, settings, a.methods, a.tasks, a.sample_steps))
        print(f"wrote {a.out / 'failures.md'} and {a.out / 'failures.json'}")
        return

    task = read_meta(a.checkpoint)["task"]
    state_layout(task)
    kwargs = {k: v for k, v in policy_env_kwargs(a.checkpoint).items() if k != "task"}
    if a.out is not None:
        from colaflow.io.checkpoint import read_config

        run = Path(a.checkpoint).resolve()
        run = run.parent if run.name == "checkpoint" else run
        seeds = list(range(a.seed0, a.seed0 + a.episodes))
        rec = classify_to(a.out, str(read_config(a.checkpoint)["method"]["id"]), run.name, a.checkpoint, seeds,
                          settings, sample_steps=a.sample_steps)
        print(f"{task}: {rec['counts']}; clipped fraction per action dim {rec['clipped_fraction']}")
        print(write_tables(a.out))
        return
    if a.trace is not None:
        for who, ckpt in (("expert", None), ("policy", a.checkpoint)):
            states, actions, ok = rollout(ckpt, task, a.trace, kwargs, a.sample_steps)
            print(f"{who}, seed {a.trace}: success {ok}")
            print("\n".join(trace(states, actions, tuple(a.window))))
        return
    rows = []
    for seed in range(a.seed0, a.seed0 + a.episodes):
        rows.append(run_episode(a.checkpoint, task, seed, kwargs, a.sample_steps))
        r = rows[-1]
        print(f"seed {seed}: success {r['success']!s:5}  lift {r['lift_cm']:5.1f} cm  closest {r['closest_cm']:4.1f} cm  "
              f"object at ({r['object_start'][0]:+.3f}, {r['object_start'][1]:.3f})", flush=True)
    s = summarize(rows, 100 * a.lift)
    print(f"{task}: success {100 * s['success']:.0f} % of {s['episodes']}; failures: {s['failed_not_lifted']} never "
          f"lifted the object by {100 * a.lift:g} cm, {s['failed_lifted']} lifted it; success with the object nearest "
          f"the middle {100 * s['success_inner_half']:.0f} %, outer half {100 * s['success_outer_half']:.0f} %; closest "
          f"hand-object distance {s['closest_cm_success']:.1f} cm (successes) vs {s['closest_cm_failure']:.1f} cm (failures)")


if __name__ == "__main__":
    main()

"""How a MetaWorld checkpoint's episodes fail: never picked the object up, or picked it up and did not finish.

    python benchmarks/failure_modes.py CHECKPOINT [--episodes 20] [--seed0 0] [--lift 0.02]

Runs seeded episodes of the checkpoint's task (the evaluation's seeds by default) and reads MetaWorld's
raw state at every step (``observation``: hand 0:3, first object 4:7, goal 36:39). Per episode: success,
how high the object rose, how close the hand came to it, and where it started. The summary splits the
failures into "not lifted" (the object never rose by ``--lift`` metres: a missed grasp) and "lifted"
(grasped, then lost or not brought to the goal), and gives success for the half of the episodes whose
object starts nearest the middle of the starts and for the outer half (a policy that regresses toward
the average demonstration fails on the outer placements first). docs/flow_diagnosis.md reads it.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch

HAND, OBJECT, GOAL = slice(0, 3), slice(4, 7), slice(36, 39)


def run_episode(checkpoint: str, task: str, seed: int, env_kwargs: dict) -> dict:
    """One seeded episode; the object's and hand's track read from the raw state."""
    from torchrl.envs.utils import step_mdp

    import envs
    from colaflow.api import load_policy

    env = envs.make_env(task, seed=seed, **env_kwargs)
    policy = load_policy(checkpoint, env=env, seed=seed)
    td = env.reset()
    states, success = [td["observation"].numpy().copy()], False
    with torch.no_grad():
        while True:
            td = env.step(policy(td))
            nxt = td["next"]
            states.append(nxt["observation"].numpy().copy())
            success = success or bool(nxt["success"].any())
            if bool(nxt["done"].any()):
                break
            td = step_mdp(td)
    env.close()
    s = np.stack(states)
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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed0", type=int, default=0)
    p.add_argument("--lift", type=float, default=0.02, help="metres the object must rise to count as picked up")
    a = p.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    torch.set_num_threads(1)
    from colaflow.api import policy_env_kwargs
    from colaflow.io.checkpoint import read_meta

    task = read_meta(a.checkpoint)["task"]
    if not task.startswith("metaworld/"):
        raise SystemExit(f"{a.checkpoint}: task {task!r} is not a MetaWorld task (the failure split reads MetaWorld's "
                         "state layout); pass a MetaWorld checkpoint")
    kwargs = {k: v for k, v in policy_env_kwargs(a.checkpoint).items() if k != "task"}
    rows = []
    for seed in range(a.seed0, a.seed0 + a.episodes):
        rows.append(run_episode(a.checkpoint, task, seed, kwargs))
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

"""How a MetaWorld checkpoint's episodes fail: never picked the object up, or picked it up and did not finish.

    python benchmarks/failure_modes.py CHECKPOINT [--episodes 20] [--seed0 0] [--lift 0.02] [--sample-steps 4]
    python benchmarks/failure_modes.py CHECKPOINT --trace 2 --window 40 120     # one episode, step by step

Runs seeded episodes of the checkpoint's task (the evaluation's seeds by default) and reads MetaWorld's
raw state at every step (``observation``: hand 0:3, first object 4:7, goal 36:39). Per episode: success,
how high the object rose, how close the hand came to it, and where it started. The summary splits the
failures into "not lifted" (the object never rose by ``--lift`` metres: a missed grasp) and "lifted"
(grasped, then lost or not brought to the goal), and gives success for the half of the episodes whose
object starts nearest the middle of the starts and for the outer half (a policy that regresses toward
the average demonstration fails on the outer placements first). docs/flow_diagnosis.md reads it.
``--sample-steps N`` samples the latent flow with ``N`` Euler steps instead of the checkpoint's own sampler.
``--trace SEED`` plays that one episode with the task's expert and with the policy and prints, for each step of
``--window``, the hand's and the object's height, the gripper opening and the action (x, y, z, grip): where the
policy's commands part from the expert's.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch

HAND, OBJECT, GOAL = slice(0, 3), slice(4, 7), slice(36, 39)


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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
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

    task = read_meta(a.checkpoint)["task"]
    if not task.startswith("metaworld/"):
        raise SystemExit(f"{a.checkpoint}: task {task!r} is not a MetaWorld task (the failure split reads MetaWorld's "
                         "state layout); pass a MetaWorld checkpoint")
    kwargs = {k: v for k, v in policy_env_kwargs(a.checkpoint).items() if k != "task"}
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

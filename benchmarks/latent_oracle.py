"""The ceiling a latent space allows: replay the expert's demonstrations through the VAE.

    python benchmarks/latent_oracle.py CHECKPOINT [--episodes 30] [--data DIR] [--out FILE.json] [--closed-loop]

For each demonstration of the checkpoint's dataset the env is reset with that demonstration's seed and
played with the policy's protocol (replan every ``replan_interval``): at step ``t`` the demonstrated chunk
``a[t : t + horizon]`` is encoded by the checkpoint's latent encoder (posterior mean), decoded, and its
first ``replan_interval`` actions are executed. A second replay executes the raw demonstrated actions (the
control: it must reproduce the expert's success, or the env is not replayable). The gap between the two
is what the latent space costs along the recorded demonstration (open loop, and cut at the demonstration's
length, so any delay counts as a failure).
The output also holds the reconstruction error of the replayed chunks per action dimension (normalised
units, the flow's and the VAE's scale): which dimensions the latent blurs. ``--data`` reads the
demonstrations from another folder than the checkpoint's ``data.dir`` (a moved dataset).
Only methods with a state-free decoder (no wrist camera) and the ``encoder``/``decoder`` attributes of
the latent-flow methods are supported.

Once a blurred chunk moves the scene off the demonstration, the recorded actions no longer fit it, while a
policy re-observes. ``--closed-loop`` adds the ceiling of a policy that re-plans, over the task's evaluation
episode length: at every replanning step the expert's own next ``horizon`` actions from the *current* state are
encoded, decoded and their first ``replan_interval`` executed (the flow's ideal output there). The expert's
chunk is read from a shadow env reset with the episode's seed and driven through the actions executed so
far (the expert is called at each of those steps too, so a phase-machine expert such as Adroit's follows
the executed trajectory), then let act ``horizon`` steps; the real env only ever receives the executed
actions. Its control executes the expert's chunks without the VAE (``closed_loop_raw_success``).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

import envs
from colaflow import keys
from colaflow.data.dataset import DemoDataset
from colaflow.errors import report_user_errors
from colaflow.io.checkpoint import load_checkpoint
from colaflow.io.recorded import executor_of


def replayed_chunks(actions: np.ndarray, horizon: int = 16, replan: int = 8) -> Iterator[tuple[int, torch.Tensor]]:
    """``(t, a[t : t + horizon])`` at ``t = 0, replan, ...``: the chunks a replay executes from. The last
    chunk is padded with its final action, as the training windows do."""
    acts = torch.as_tensor(actions, dtype=torch.float32)
    for t in range(0, len(acts), replan):
        chunk = acts[t : t + horizon]
        if len(chunk) < horizon:
            chunk = torch.cat([chunk, chunk[-1:].expand(horizon - len(chunk), -1)])
        yield t, chunk


@torch.no_grad()
def reconstruct_normalized(method, norm: torch.Tensor) -> torch.Tensor:
    """The VAE's reconstruction (posterior mean) of normalised chunks ``[B, H, A]``."""
    return method.decoder(method.encoder(norm)[0], None)


def reconstruct(method, chunk: torch.Tensor) -> torch.Tensor:
    """Unnormalised VAE reconstruction (posterior mean) of one chunk ``[H, A]``."""
    norm = method.normalizer.normalize(keys.ACTION, chunk[None])
    return method.normalizer.unnormalize(keys.ACTION, reconstruct_normalized(method, norm))[0]


def chunk_errors(method, actions: list[np.ndarray], horizon: int = 16, replan: int = 8) -> dict[str, list[float]]:
    """Per action dimension, the mean squared and the largest absolute reconstruction error (normalised
    units) over the chunks a latent replay encodes (``replayed_chunks`` of every demonstration)."""
    errs = []
    for a in actions:
        for _, chunk in replayed_chunks(a, horizon, replan):
            norm = method.normalizer.normalize(keys.ACTION, chunk[None])
            errs.append((reconstruct_normalized(method, norm) - norm)[0])  # [H, A]
    err = torch.cat(errs)
    return {"mse": err.pow(2).mean(0).tolist(), "max_abs": err.abs().amax(0).tolist()}


def replay(env, actions: np.ndarray, seed: int, success_mode: str, method=None, horizon: int = 16,
           replan: int = 8) -> bool:
    """Play ``actions`` (raw, or through ``method``'s VAE chunk by chunk) from the reset of ``seed``."""
    env.set_seed(seed)
    td = env.reset()
    flags = []
    n = len(actions)
    for t, chunk in replayed_chunks(actions, horizon, replan):
        run = reconstruct(method, chunk) if method is not None else chunk
        for a in run[: min(replan, n - t)]:
            td.set(keys.ACTION, a)
            td = env.step(td)
            nxt = td.get("next")
            flags.append(bool(nxt.get(keys.SUCCESS).any()))
            td = nxt
    return any(flags) if success_mode == "any" else flags[-1]


def expert_chunk(shadow, expert, seed: int, executed: list[torch.Tensor], horizon: int = 16) -> torch.Tensor:
    """The expert's next ``horizon`` actions ``[horizon, A]`` from the state that ``executed`` leads to after
    the reset of ``seed``, simulated in ``shadow`` (a second env of the task; the expert acts in it)."""
    shadow.set_seed(seed)
    td = shadow.reset()
    for a in executed:
        expert(td)  # a phase-machine expert follows the executed trajectory; its action is not used
        td.set(keys.ACTION, a)
        td = shadow.step(td).get("next")
    chunk = []
    for _ in range(horizon):
        td = expert(td)
        chunk.append(td.get(keys.ACTION).clone())
        td = shadow.step(td).get("next")
    return torch.stack(chunk)


def closed_loop_replay(env, shadow, expert, seed: int, success_mode: str, episode_len: int, method=None,
                       horizon: int = 16, replan: int = 8) -> bool:
    """One episode that replans like the policy: every ``replan`` steps the expert's chunk from the current
    state (``expert_chunk``), raw or through ``method``'s VAE, of which the first ``replan`` actions run."""
    env.set_seed(seed)
    td = env.reset()
    executed: list[torch.Tensor] = []
    success = False
    while len(executed) < episode_len:
        chunk = expert_chunk(shadow, expert, seed, executed, horizon)
        run = reconstruct(method, chunk) if method is not None else chunk
        for a in run[: min(replan, episode_len - len(executed))]:
            td.set(keys.ACTION, a)
            td = env.step(td)
            nxt = td.get("next")
            success = bool(nxt.get(keys.SUCCESS).any())
            if success and success_mode == "any":
                return True  # judged at any step: the rest of the episode cannot change it
            executed.append(a)
            td = nxt
    return success  # the final step's ("any": no step succeeded, so False)


@report_user_errors
def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--episodes", type=int, default=30, help="demonstrations to replay (from the first)")
    p.add_argument("--data", type=Path, default=None, help="the demonstrations (default: the checkpoint's data.dir)")
    p.add_argument("--out", type=Path, default=None, help="write the result as JSON here")
    p.add_argument("--closed-loop", action="store_true",
                   help="also replan from the current state with the expert's own chunks (raw and through the VAE)")
    args = p.parse_args(argv)
    method, cfg, meta = load_checkpoint(args.checkpoint)
    if getattr(method, "wrist_encoder", None) is not None or not hasattr(method, "decoder"):
        raise SystemExit(f"method {meta['method']!r}: the oracle needs a latent VAE without wrist camera")
    method.eval()
    data = args.data if args.data is not None else cfg.get("data", {}).get("dir")
    if data is None:
        raise SystemExit(f"{args.checkpoint}: the checkpoint records no data.dir; pass the demonstrations with --data DIR")
    ds = DemoDataset(data)
    task = ds.meta["task"]
    env = envs.make_env(task, n_obs_steps=1, modalities=())
    mode = envs.success_mode(task)
    ep = ds.frames.get(keys.EPISODE)
    act = ds.frames.get(keys.ACTION)
    seeds = ds.meta["episode_seeds"]
    raw, latent, demos = [], [], []
    sm = method.shape_meta
    every = executor_of(meta).replan_interval  # actions of each chunk executed before re-planning
    for e in range(min(args.episodes, ds.meta["n_episodes"])):
        a = act[ep == e].numpy()
        demos.append(a)
        raw.append(replay(env, a, seeds[e], mode))
        latent.append(replay(env, a, seeds[e], mode, method, sm.horizon, every))
    out = {"checkpoint": str(args.checkpoint), "task": task, "episodes": len(raw),
           "raw_replay_success": float(np.mean(raw)), "latent_replay_success": float(np.mean(latent)),
           "recon_per_dim": chunk_errors(method, demos, sm.horizon, every)}
    if args.closed_loop:
        episode_len = envs.default_episode_len(task)
        shadow = envs.make_env(task, n_obs_steps=1, modalities=(), episode_len=episode_len + sm.horizon)
        expert = envs.make_expert(task, shadow)
        loops = {"closed_loop_raw_success": None, "closed_loop_latent_success": method}
        for name, through in loops.items():
            wins = [closed_loop_replay(env, shadow, expert, seeds[e], mode, episode_len, through, sm.horizon,
                                       every) for e in range(len(raw))]
            out[name] = float(np.mean(wins))
        shadow.close()
    env.close()
    print(json.dumps(out, indent=1))
    if args.out is not None:
        args.out.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()

"""Success and smoothness of latent-flow checkpoints by the number of Euler steps of their sampler (and its temperature).

    python benchmarks/sampler_steps.py SWEEP [SWEEP ...] [--steps 1 2 4 10] [--noise-scales 1 0.5] [--candidates 1 16]
        [--select coherence mode both] [--episodes 50] [--out FILE.md]

Every ``results.json`` below the given folders that belongs to a latent-flow run (its checkpoint beside it)
is re-evaluated with ``sample_steps=N sampler=euler`` for each ``N`` of ``--steps`` but 1, on the same seeded
episodes as its own evaluation (``recipes/evaluate.py checkpoint=... sample_steps=N sampler=euler``, into
``<run>/eval_euler<N>/``); ``N = 1`` is the run's own evaluation (one step is the same for every sampler). ``--noise-scales`` adds, for
each step count above 1, the base noise scaled by each value (the sampler's temperature: ``noise_scale=S``, into
``<run>/eval_euler<N>_noise<S>/``): below 1 a sample is drawn nearer the middle of the learned distribution
(one step from scaled noise stays near the mean: ``recipes/evaluate.py noise_scale=S``). ``--candidates`` adds, for each
of those, that many chunks sampled per re-plan of which one is kept by each criterion of ``--select``: the one continuing
the executed chunk (``coherence``), the samples' medoid (``mode``) or both (``candidates=C select=...``, into
``<run>/eval_euler<N>[_noise<S>]_select<C>[_<select>]/``, no suffix for coherence;
docs/findings.md, "One flow step returns the conditional mean").
A folder that already holds a finished evaluation with the same settings is reused, so an interrupted
benchmark continues where it stopped. The first table gives, per run, success and smoothness at each step count,
and below it the mean over runs and the seed-paired change against one step; the second, per task, the mean ± std
over its seeds and the mean over tasks (the chunk latency of each step
count: ``benchmarks/benchmark_latency.py --methods colaflow_nowrist colaflow_nowrist:sample_steps=4,sampler=euler``,
timed in one process; an evaluation's own latency shares the machine with its rollouts).
Why: one step of a flow-matching field returns about the conditional mean latent, which washes out
demonstrations whose timing the observation does not fix; Euler steps draw a sample (
docs/findings.md, "One flow step returns the conditional mean").
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np


def latent_flow_runs(folders: list[Path]) -> list[tuple[Path, dict]]:
    """Run folders (``results.json`` + ``checkpoint/``) below ``folders`` whose method samples a latent flow,
    each with its results."""
    runs = []
    for folder in folders:
        for res in sorted(folder.rglob("results.json")):
            run = res.parent
            if run.name.startswith("eval") or not (run / "checkpoint" / "meta.json").is_file():
                continue  # an evaluation's own folder, or a run without its checkpoint
            doc = json.loads(res.read_text())
            method = doc.get("config", {}).get("method", {})
            if "sampler" in method or str(method.get("id", "")).startswith(("colaflow", "vqflow")):
                runs.append((run, doc))
    return runs


def variant_dir(steps: int, noise_scale: float, candidates: int = 1, select: str = "coherence") -> str:
    """The evaluation folder of ``steps`` Euler steps from base noise scaled by ``noise_scale``, keeping one of
    ``candidates`` chunks by ``select``."""
    return (f"eval_euler{steps}" + ("" if noise_scale == 1.0 else f"_noise{noise_scale:g}")
            + ("" if candidates == 1 else f"_select{candidates}" + ("" if select == "coherence" else f"_{select}")))


def evaluate_steps(run: Path, own: dict, steps: int, episodes: int, noise_scale: float = 1.0,
                   candidates: int = 1, select: str = "coherence") -> dict:
    """``run``'s checkpoint with ``steps`` Euler steps from base noise scaled by ``noise_scale``, keeping one of
    ``candidates`` chunks by ``select`` (``own``, its results, for the run's own sampler); reused when finished."""
    if steps == 1 and noise_scale == 1.0 and candidates == 1:
        return own
    seeds = list(own["settings"]["seeds"])[:episodes]
    out = run / variant_dir(steps, noise_scale, candidates, select)
    done = out / "results.json"
    if done.is_file():
        doc = json.loads(done.read_text())
        if doc["settings"].get("seeds") == seeds:
            return doc
    import envs
    from colaflow.eval.config import EvalConfig
    from colaflow.eval.recipe import evaluate_checkpoint

    eval_cfg = EvalConfig(episodes=len(seeds), seed0=int(seeds[0]), num_envs=1, progress=False, plots=False)
    sampling = {"sample_steps": steps, "sampler": "euler", "noise_scale": None if noise_scale == 1.0 else noise_scale,
                "candidates": None if candidates == 1 else candidates,
                "select": None if candidates == 1 or select == "coherence" else select}
    return evaluate_checkpoint(run / "checkpoint", eval_cfg, simulator=envs, out_dir=out, verbose=False,
                               settings={k: v for k, v in sampling.items() if v is not None})


def row_values(doc: dict) -> tuple[float, float]:
    a = doc["aggregated"]
    return float(a["pc_success"]), float(a["smoothness_mean"])


Variant = tuple[int, float, int, str]  # (Euler steps, base-noise scale, candidates per re-plan, how one is kept)


def variant_name(v: Variant) -> str:
    n, scale, cands, select = v
    return (f"{n} step{'s' * (n > 1)}" + ("" if scale == 1.0 else f", noise {scale:g}")
            + ("" if cands == 1 else f", select {cands}" + ("" if select == "coherence" else f" {select}")))


def table(rows: list[tuple[str, str, int, dict[Variant, tuple[float, float]]]], variants: list[Variant]) -> str:
    """Markdown: one line per run, then the means and the paired change against the first variant."""
    head = "| task | method | seed | " + " | ".join(f"{variant_name(v)}: success / smoothness" for v in variants) + " |"
    lines = [head, "|---|---|---:|" + "---:|" * len(variants)]
    for task, method, seed, vals in rows:
        cells = [f"{vals[v][0]:.0f} % / {vals[v][1]:.4f}" for v in variants]
        lines.append(f"| {task} | {method} | {seed} | " + " | ".join(cells) + " |")
    succ = {v: np.array([vals[v][0] for *_, vals in rows]) for v in variants}
    lines.append(f"| **mean over {len(rows)} runs** | | | " + " | ".join(
        f"**{succ[v].mean():.1f} %** / {np.mean([vals[v][1] for *_, vals in rows]):.4f}" for v in variants) + " |")
    base = succ[variants[0]]
    diffs = []
    for v in variants[1:]:
        d = succ[v] - base
        se = d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
        diffs.append(f"{variant_name(v)} vs {variant_name(variants[0])}: {d.mean():+.1f} points (s.e. {se:.1f}; "
                     f"{int((d > 0).sum())} up / {int((d == 0).sum())} level / {int((d < 0).sum())} down)")
    return "\n".join(lines) + "\n\nPaired change in success: " + "; ".join(diffs) + "."


def per_task(rows: list[tuple[str, str, int, dict[Variant, tuple[float, float]]]], variants: list[Variant]) -> str:
    """Markdown: success per task and method, mean ± std over its seeds, then the mean over tasks (each task
    weighs the same however many seeds it has)."""
    groups: dict[tuple[str, str], list[dict[Variant, tuple[float, float]]]] = {}
    for task, method, _, vals in rows:
        groups.setdefault((task, method), []).append(vals)
    lines = ["| task | method | seeds | " + " | ".join(variant_name(v) for v in variants) + " | change vs "
             + variant_name(variants[0]) + " |", "|---|---|---:|" + "---:|" * (len(variants) + 1)]
    means = {v: [] for v in variants}
    for (task, method), runs in sorted(groups.items()):
        cells = []
        for v in variants:
            x = np.array([r[v][0] for r in runs])
            means[v].append(x.mean())
            cells.append(f"{x.mean():.1f} ± {x.std():.1f} %" if len(x) > 1 else f"{x.mean():.1f} %")
        change = ", ".join(f"{np.mean([r[v][0] - r[variants[0]][0] for r in runs]):+.1f}" for v in variants[1:])
        lines.append(f"| {task} | {method} | {len(runs)} | " + " | ".join(cells) + f" | {change} |")
    lines.append(f"| **mean over {len(groups)} tasks** | | | " + " | ".join(f"**{np.mean(means[v]):.1f} %**"
                                                                           for v in variants) + " | "
                 + ", ".join(f"{np.mean(means[v]) - np.mean(means[variants[0]]):+.1f}" for v in variants[1:]) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="+", type=Path, help="sweep or run folders holding results.json")
    p.add_argument("--steps", nargs="+", type=int, default=[1, 2, 4, 10])
    p.add_argument("--noise-scales", nargs="+", type=float, default=[1.0],
                   help="base-noise scales (temperatures) evaluated at every step count above 1; 1: the learned distribution")
    p.add_argument("--candidates", nargs="+", type=int, default=[1],
                   help="chunks sampled per re-plan (the one continuing the executed chunk kept), evaluated with every "
                        "step count above 1 and scale; 1: one chunk, as trained")
    p.add_argument("--select", nargs="+", default=["coherence"], choices=["coherence", "mode", "both"],
                   help="how one of --candidates above 1 is kept: coherence (continues the executed chunk), mode "
                        "(the samples' medoid), both")
    p.add_argument("--episodes", type=int, default=None, help="default: each run's own episode count")
    p.add_argument("--out", type=Path, default=None, help="markdown file for the table")
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)
    steps = sorted(set(args.steps))
    if steps[0] != 1 or any(n < 1 for n in steps):
        raise SystemExit(f"--steps {args.steps}: include 1 (the runs' own evaluation, the baseline) and only counts >= 1")
    if any(not scale >= 0 for scale in args.noise_scales):
        raise SystemExit(f"--noise-scales {args.noise_scales}: scales of the base noise are >= 0 (1: unchanged)")
    if any(c < 1 for c in args.candidates):
        raise SystemExit(f"--candidates {args.candidates}: chunks per re-plan are counts >= 1 (1: unchanged)")
    scales = sorted(set(args.noise_scales) | {1.0}, reverse=True)  # 1 first: its 1-step column is the baseline
    cands = sorted(set(args.candidates) | {1})
    selects = list(dict.fromkeys(args.select))
    variants = [(1, 1.0, 1, "coherence")] + [(n, scale, c, sel) for c in cands for sel in (selects if c > 1 else ["coherence"])
                                             for scale in scales for n in steps if n > 1]
    runs = latent_flow_runs(args.folders)
    if not runs:
        raise SystemExit(f"no latent-flow run (results.json with checkpoint/) below {[str(f) for f in args.folders]}; "
                         "pass the folders a sweep or the main job wrote")
    rows = []
    for run, own in runs:
        episodes = args.episodes or int(own["n_episodes"])
        vals = {(n, scale, c, sel): row_values(evaluate_steps(run, own, n, episodes, scale, c, sel))
                for n, scale, c, sel in variants}
        rows.append((own["task"], own["method"], int(own["seed"]), vals))
        print(f"{own['task']} seed {own['seed']}: " + ", ".join(f"{variant_name(v)}: {vals[v][0]:.0f} %"
                                                              for v in variants), flush=True)
    cmd = "python benchmarks/sampler_steps.py " + " ".join(argv if argv is not None else sys.argv[1:])
    text = (f"Euler steps of the latent flow's sampler, on each run's own evaluation episodes. Command: `{cmd}`\n\n"
            + table(rows, variants) + "\n\nPer task (mean ± std over seeds; std over the seeds' 50-episode "
            "successes):\n\n" + per_task(rows, variants))
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return text


if __name__ == "__main__":
    main()

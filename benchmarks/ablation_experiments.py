"""The paper's long-horizon, perturbation and encoder experiments in simulation (docs/ablations.md).

    python benchmarks/ablation_experiments.py longhorizon    # Flow Policy vs VQ-Flow vs CoLA-Flow
    python benchmarks/ablation_experiments.py perturbation   # CoLA-Flow (wrist) vs CoLA-NoWrist, target moved
    python benchmarks/ablation_experiments.py encoder        # CoLA-Flow vs CoLA-DP3Enc on pick-and-place
    python benchmarks/ablation_experiments.py encoder --seeds 0 1 2 --budget paper

Each (method, task, training seed) is trained once by the main job (`recipes/colaflow_offline.py`,
which also collects the demonstrations when absent) under `<out>/train/<method>/<task>/seed<s>`;
the perturbation and encoder experiments share their pick-and-place checkpoints. Every experiment
then evaluates the checkpoints with its own env options (`envs.EnvConfig`: the long-horizon run
with the protective-stop monitor on, and again with it off into `<experiment>_unmonitored`, the
perturbation run with the target perturbation on) into `<out>/<experiment>/<method>/seed<s>/results.json`.
Resumable: a finished evaluation is reused, a training resumes from its checkpoint. The experiment's section of docs/ablations.md (between
`<!-- <experiment>:begin -->` and `:end` markers) is rewritten with the measured table, the
budget, the command and the paper's numbers; the long-horizon run also writes the figure of the
executed actions of the three methods.
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from colaflow.eval.results import load_actions, load_results  # noqa: E402

PICK_PLACE = "metaworld/pick-place-v3"
LONG = "longhorizon/pick-place-3"


@dataclass(frozen=True)
class Experiment:
    """What one experiment trains, how it evaluates, and what the paper reports."""

    title: str
    task: str
    methods: tuple[str, ...]
    eval_env: dict[str, Any]
    paper: dict[str, dict[str, float]]  # method -> {metric: value}
    paper_note: str
    columns: tuple[str, ...] = ("success", "latency", "smoothness")
    # also evaluate without the protective-stop monitor (columns ending in "_off"): what the policy
    # does when nothing stops it, beside what a real arm's safety controller would let it do
    also_unmonitored: bool = False


EXPERIMENTS: dict[str, Experiment] = {
    "longhorizon": Experiment(
        title="Long-horizon multi-object pick-and-place",
        task=LONG,
        methods=("flowpolicy", "vqflow", "colaflow"),
        eval_env={"protective_stop": True},
        paper={"flowpolicy": {"success": 20, "smoothness": 0.22}, "vqflow": {"success": 70, "smoothness": 0.053},
               "colaflow": {"success": 80, "smoothness": 0.02}},
        paper_note="Paper Sec. IV-D, real Franka, multi-object pick-and-place; Flow Policy's oscillations "
                   "trigger protective stops (no count given).",
        columns=("success", "objects", "stops", "failures", "success_off", "objects_off", "stops_moving_off",
                 "breaks_off", "at_replan_off", "latency", "smoothness_off"),
        also_unmonitored=True,
    ),
    "perturbation": Experiment(
        title="Target perturbation (30-60 % of the gripper's maximum opening)",
        task=PICK_PLACE,
        methods=("colaflow", "colaflow_nowrist"),
        eval_env={"perturbation": {"within": 0.1, "fraction": [0.3, 0.6], "seed": 0}},
        paper={"colaflow": {"success": 90}, "colaflow_nowrist": {"success": 30}},
        paper_note="Paper Sec. IV-E, real robot, target moved by 30-60 % of the maximum end-effector opening.",
        columns=("success", "perturbed", "latency", "smoothness"),
    ),
    "encoder": Experiment(
        title="Geometry-aware encoder vs DP3 encoder on pick-and-place",
        task=PICK_PLACE,
        methods=("colaflow", "colaflow_dp3enc"),
        eval_env={},
        paper={"colaflow": {"success": 85}, "colaflow_dp3enc": {"success": 70}},
        paper_note="Paper Sec. IV-E, pick-and-place.",
    ),
}

BUDGETS: dict[str, list[str]] = {
    # a smoke-level CPU budget: every stage trains, far from converged
    "tiny": ["data.episodes=10", "train.steps.latent=300", "train.steps.flow=200", "train.steps.main=200",
             "train.batch_size=32"],
    # the main job's CPU defaults (docs: README "Measured default run")
    "cpu": [],
    # the paper's protocol: 150 epochs per stage, 12 observation steps
    "paper": ["+preset=paper"],
}


def method_config(method: str) -> dict[str, Any]:
    """A method's config as the main job composes it."""
    from colaflow.training.config_schema import compose_method_config

    return compose_method_config(method, ROOT / "recipes" / "configs")


def unet_cpu_widths(method: str) -> list[str]:
    """Flow Policy's UNet at the CPU widths (the paper's `down_dims` / 4), as in docs/usage.md, "Comparison protocols"."""
    cfg = method_config(method)
    if "down_dims" in cfg:
        return [f"method.down_dims=[{','.join(str(d // 4) for d in cfg['down_dims'])}]"]
    return []


def run(cmd: list[str]) -> None:
    print("+", shlex.join(cmd), flush=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    subprocess.run(cmd, cwd=ROOT, check=True, env=env)


def train(method: str, task: str, seed: int, out: Path, budget: list[str], episodes: int, extra: list[str]) -> Path:
    """Train (or resume) one checkpoint with the main job; returns the run folder."""
    run_dir = out / "train" / method / task / f"seed{seed}"
    if (run_dir / "results.json").exists():
        print(f"= {run_dir} is trained", flush=True)
        return run_dir
    run([sys.executable, "recipes/colaflow_offline.py", f"method={method}", f"task={task}", f"seed={seed}",
         f"out={run_dir}", f"data.dir={out / 'data' / task}", f"eval.episodes={episodes}", "eval.num_envs=1",
         "eval.progress=false", *unet_cpu_widths(method), *budget, *extra])
    return run_dir


def evaluate(exp: Experiment, name: str, method: str, seed: int, run_dir: Path, out: Path, episodes: int) -> Path:
    """Evaluate a checkpoint with the experiment's env options (none: the task as trained) into the
    experiment's own folder, so that experiments sharing a checkpoint each get their episodes."""
    dest = out / name / method / f"seed{seed}"
    if (dest / "results.json").exists():
        print(f"= {dest}/results.json exists; reusing it", flush=True)
        return dest / "results.json"
    import envs
    from colaflow.eval.config import EvalConfig
    from colaflow.eval.recipe import evaluate_checkpoint

    evaluate_checkpoint(run_dir / "checkpoint", EvalConfig(episodes=episodes, threads=1, progress=False), simulator=envs,
                        out_dir=dest,
                        env_overrides=exp.eval_env)
    return dest / "results.json"


def _mean(values: list[float | None]) -> str:
    v = [x for x in values if x is not None]
    if not v:
        return "—"
    return f"{np.mean(v):.3g}" + (f" ± {np.std(v):.2g}" if len(v) > 1 else "")


def table(exp: Experiment, docs: dict[str, list[dict]], docs_off: dict[str, list[dict]] | None = None) -> str:
    """Markdown table: measured figures (mean ± std over training seeds) beside the paper's; columns
    ending in ``_off`` come from the evaluation without the protective-stop monitor (``docs_off``)."""
    heads = {"success": "success (%)", "objects": "objects placed (of 3)", "stops": "protective stops",
             "failures": "other failures", "perturbed": "perturbed episodes", "latency": "latency median (ms)",
             "smoothness": "smoothness", "success_off": "success, monitor off (%)",
             "objects_off": "objects placed, monitor off", "smoothness_off": "smoothness, monitor off",
             "stops_moving_off": "monitor off: episodes whose commands break a limit after the start",
             "breaks_off": "monitor off: limit breaks per episode", "at_replan_off": "of them at a replanning step (%)"}
    metric = {"success": "pc_success", "objects": "objects_placed_mean", "stops": "protective_stops",
              "failures": "failures_other", "perturbed": "perturbed_episodes", "latency": "latency_ms_median",
              "smoothness": "smoothness_mean"}
    metric |= {f"{c}_off": metric[c] for c in ("success", "objects", "smoothness")}
    metric |= {"stops_moving_off": "stops_after_start", "breaks_off": "limit_breaks_per_episode",
               "at_replan_off": "limit_breaks_at_replan_pct"}  # added by count_stops_after_start
    lines = ["| method | " + " | ".join(heads[c] for c in exp.columns) + " | episodes x seeds | paper success (%) | "
             "paper smoothness |", "|---|" + "---:|" * (len(exp.columns) + 3)]
    marked = False
    for method in exp.methods:
        ds = docs.get(method, [])
        ds_off = (docs_off or {}).get(method, [])
        cells = [_mean([d["aggregated"].get(metric[c]) for d in (ds_off if c.endswith("_off") else ds)])
                 for c in exp.columns]
        paper, mark = paper_figures(exp, method)
        n = f"{ds[0]['n_episodes']} x {len(ds)}" if ds else "not run"
        lines.append(f"| {method} | " + " | ".join(cells) + f" | {n} | {paper.get('success', '—')}{mark} | "
                     f"{paper.get('smoothness', '—')}{mark if 'smoothness' in paper else ''} |")
        marked = marked or bool(mark)
    if marked:
        lines += ["", "† the paper's figure for the method this variant changes (`variant_of` in its config)."]
    return "\n".join(lines)


def paper_figures(exp: Experiment, method: str) -> tuple[dict[str, float], str]:
    """The paper's figures for ``method``, else for the method it is a variant of (marked †)."""
    if method in exp.paper:
        return exp.paper[method], ""
    base = method_config(method).get("variant_of")
    return (exp.paper[base], " †") if base in exp.paper else ({}, "")


def count_stops_after_start(task: str, docs: dict[str, list[dict]], dirs: dict[str, list[Path]]) -> None:
    """Add ``aggregated.stops_after_start`` to each unmonitored result: the episodes whose executed
    commands break a protective-stop limit among themselves (``from_rest=False``: the start from
    rest is not judged), i.e. the stops that oscillation, not a fast first command, would cause; and
    the steps that break a limit per episode, with the share of them at the first action of a chunk
    (a replanning step: the jump between two predicted chunks)."""
    import envs
    from colaflow.io.checkpoint import read_meta
    from colaflow.io.recorded import executor_of
    from envs.protective_stop import ProtectiveStop, ProtectiveStopSpec, breaking_steps

    env = envs.make_env(task, modalities=())
    try:
        monitor = ProtectiveStop.for_env(env.base_env._env, ProtectiveStopSpec())
    finally:
        env.close()
    spec = ProtectiveStopSpec(from_rest=False)
    for method, ds in docs.items():
        for doc, path in zip(ds, dirs[method], strict=True):
            per_episode = [breaking_steps(a, monitor.scale, monitor.dt, spec)
                           for a in load_actions(path.parent).values()]
            agg = doc["aggregated"]
            agg["stops_after_start"] = sum(len(b) > 0 for b in per_episode)  # a stop is the first break
            every = executor_of(read_meta(doc["checkpoint"])).replan_interval
            breaks = np.concatenate(per_episode)
            agg["limit_breaks_per_episode"] = len(breaks) / max(1, len(per_episode))
            agg["limit_breaks_at_replan_pct"] = 100.0 * float(np.mean(breaks % every == 0)) if len(breaks) else None


def write_section(doc: Path, name: str, text: str) -> None:
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    s = doc.read_text() if doc.exists() else "# Ablations\n"
    block = f"{begin}\n{text}\n{end}"
    s = s[: s.index(begin)] + block + s[s.index(end) + len(end):] if begin in s else s.rstrip() + "\n\n" + block + "\n"
    doc.write_text(s)


def action_figure(exp: Experiment, results: dict[str, list[Path]], path: Path, note: str = "") -> Path | None:
    """The executed actions of the first evaluation episode of each method, overlaid per dimension."""
    from colaflow.eval.plots import plot_actions

    runs = {}
    for method in exp.methods:
        if results.get(method):
            acts = load_actions(results[method][0].parent)
            runs[method] = acts[min(acts)]
    if not runs:
        return None
    return plot_actions(runs, path, low=[-1.0] * 4, high=[1.0] * 4, dt=0.0125,
                        dim_names=("hand dx", "hand dy", "hand dz", "gripper"),
                        title=f"{exp.title}: executed actions, first evaluation episode{note}")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiment", choices=sorted(EXPERIMENTS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds (the paper: 3)")
    p.add_argument("--budget", choices=sorted(BUDGETS), default="tiny")
    p.add_argument("--episodes", type=int, default=50, help="evaluation episodes per checkpoint (paper: 50)")
    p.add_argument("--extra", nargs="*", default=["threads=1"], help="more overrides for every training run")
    p.add_argument("--methods", nargs="+", help="methods to compare instead of the experiment's (e.g. a "
                   "no-wrist variant); the paper column then shows the paper's figure of the method it varies")
    p.add_argument("--out", type=Path, default=ROOT / "outputs" / "ablations")
    p.add_argument("--doc", type=Path, default=ROOT / "docs" / "ablations.md")
    args = p.parse_args(argv)
    if args.episodes < 1:
        raise SystemExit(f"--episodes {args.episodes}: an evaluation needs at least one episode")
    exp = EXPERIMENTS[args.experiment]
    if args.methods:
        exp = replace(exp, methods=tuple(args.methods))
    results: dict[str, list[Path]] = {}
    unmonitored: dict[str, list[Path]] = {}
    for method in exp.methods:
        for seed in args.seeds:
            # the training run's own evaluation is one episode: each experiment evaluates separately
            run_dir = train(method, exp.task, seed, args.out, BUDGETS[args.budget], 1, args.extra)
            results.setdefault(method, []).append(evaluate(exp, args.experiment, method, seed, run_dir, args.out,
                                                           args.episodes))
            if exp.also_unmonitored:
                off = replace(exp, eval_env={k: v for k, v in exp.eval_env.items() if k != "protective_stop"})
                unmonitored.setdefault(method, []).append(
                    evaluate(off, f"{args.experiment}_unmonitored", method, seed, run_dir, args.out, args.episodes))
    docs = {m: [load_results(r) for r in rs] for m, rs in results.items()}
    docs_off = {m: [load_results(r) for r in rs] for m, rs in unmonitored.items()}
    if docs_off:
        count_stops_after_start(exp.task, docs_off, unmonitored)
    command = "python benchmarks/ablation_experiments.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    partial = args.budget != "paper" or len(args.seeds) < 3 or args.episodes < 50
    budget = " ".join(BUDGETS[args.budget]) or "the main job's CPU defaults"
    if [x for x in args.extra if x != "threads=1"]:
        budget += "; for every run also " + " ".join(args.extra)
    lines = [
        f"### {exp.title}" + (" (partial: not the paper's protocol)" if partial else ""),
        "",
        f"Task `{exp.task}`; evaluation env options {exp.eval_env or '{} (none)'}; budget `{args.budget}` "
        f"({budget}; UNet baselines at the CPU widths); training seeds {args.seeds}; {args.episodes} "
        f"evaluation episodes per checkpoint. {exp.paper_note}",
        f"Command: `{command.strip()}`",
        "",
        table(exp, docs, docs_off),
    ]
    if args.experiment == "longhorizon":  # the unmonitored episodes: a stopped one may be a single step
        fig = action_figure(exp, unmonitored or results, ROOT / "docs" / "img" / "ablation_longhorizon_actions.png",
                            note=" (protective stop off)" if unmonitored else "")
        if fig is not None:
            lines += ["", f"![executed actions](img/{fig.name})"]
    text = "\n".join(lines)
    write_section(args.doc, args.experiment, text)
    print(text)


if __name__ == "__main__":
    main()

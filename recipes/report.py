"""Tabulate evaluations: the paper's Table II, success per suite group, a per-task table, figures.

    python recipes/report.py outputs/sweeps/quick                       # a sweep folder (docs/usage.md, "Sweeps")
    python recipes/report.py outputs/*/*/*/results.json --out outputs/report
    python recipes/report.py run_a/results.json run_b/ --baseline dp3 --suite paper37

Each argument is a results.json, a folder holding one, or a sweep folder (every results.json below
it is read). Runs of one method and task with different training seeds are averaged (mean ± std
over seeds). The suite groups (Adroit; MetaWorld easy / medium / hard / very hard) come from
``--suite`` or from the runs' own config (``suite=`` of the sweep). The runs a sweep expects come
from its launches (``launches/`` and ``multirun.yaml``) and from suite x (method, seed) seen; the report says how many are
missing and marks itself PARTIAL when any are; each missing run's folder is read for what it holds
(running now, the checkpoint a rerun resumes from, or not started) and the time the missing runs need
is estimated from the finished runs' wall time. Writes ``report.md``, ``report.png`` (per task) and
``smoothness.png`` (per group, lower is smoother) into ``--out`` (default: ``<sweep>/report``).

An ablation is the same method under another config, so its sweep has the same method id as the
default's. ``--label sweep`` names each run ``<method>@<sweep folder>`` and ``--paired LABEL`` adds
the seed-paired differences against one of them (the runs of both that share task and seed)::

    python recipes/report.py SWEEPS/default SWEEPS/last_frame --label sweep \
        --paired colaflow_nowrist@default --out SWEEPS/compare

Result records (``benchmarks/results/*.jsonl``, one JSON object per line) are what the docs' tables are
rendered from. A finished sweep becomes records of a study (one heading of docs/results.md); a run already
recorded (same method, task, seed and config hash) is skipped, so adding a sweep twice adds nothing::

    python recipes/report.py SWEEP --add-records "Quick suite at equal CPU time" [--control] [--variant TEXT]
    python recipes/report.py --render            # docs/results.md and the README's table from the records
    python recipes/report.py --render --check    # exit 1 when either differs from what the records render
"""

from __future__ import annotations

import argparse
import re
import shlex
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import OmegaConf

from colaflow.eval import result_records
from colaflow.eval.plots import plot_group_bars, plot_report
from colaflow.eval.result_records import append_records, config_hash, git_head
from colaflow.eval.results import load_results
from colaflow.eval.sweep import (
    LAUNCHES,
    expected_runs,
    find_results,
    launch_jobs,
    missing_runs,
    time_left,
)
from colaflow.eval.tables import (
    BENCHMARK_NAMES,
    GROUP_NAMES,
    benchmark_of,
    common_runs,
    group_stats,
    group_table,
    paired_table,
    paper_table,
    seed_group_stats,
    task_table,
)
from colaflow.io.recorded import run_executor
from colaflow.policies.registry import method_class, registry_id
from colaflow.training.run_folder import run_folder_state

ROOT = Path(__file__).resolve().parents[1]
SUITES = ROOT / "recipes" / "configs" / "suite"


def suite_groups(name: str) -> dict[str, list[str]]:
    """The groups of ``recipes/configs/suite/<name>.yaml``."""
    path = SUITES / f"{name}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in SUITES.glob("*.yaml"))
        raise SystemExit(f"no suite {name!r} (no {path}); known suites: {', '.join(known)}")
    return {g: list(t) for g, t in OmegaConf.load(path).suite.groups.items()}


def _groups(docs: Sequence[Mapping[str, Any]], suite: str | None) -> tuple[dict[str, list[str]], str | None]:
    """Suite groups: ``--suite``, else the runs' config, else one group per benchmark."""
    if suite:
        return suite_groups(suite), suite
    for d in docs:
        s = (d.get("config") or {}).get("suite") or {}
        if s.get("groups"):
            return {g: list(t) for g, t in s["groups"].items()}, s.get("name")
    by_bench: dict[str, list[str]] = {}
    for d in docs:
        by_bench.setdefault(benchmark_of(d["task"]), [])
        if d["task"] not in by_bench[benchmark_of(d["task"])]:
            by_bench[benchmark_of(d["task"])].append(d["task"])
    return by_bench, None


def _load(paths: Sequence[str], by_sweep: bool = False) -> tuple[list[dict[str, Any]], list[Path], list[Path]]:
    """Results documents, their files, and the sweep folders among ``paths`` (``by_sweep``: each
    run's method renamed ``<method>@<sweep folder>``)."""
    files: list[Path] = []
    sweeps: list[Path] = []
    docs: list[dict[str, Any]] = []
    for p in map(Path, paths):
        if p.is_dir() and not (p / "results.json").is_file():
            found = find_results(p)
            if not found and not (p / "multirun.yaml").is_file():
                raise SystemExit(f"{p} holds no results.json and no multirun.yaml; pass a sweep folder or results files")
            files += found
            sweeps.append(p)
            docs += [_relabel(load_results(f), p.name if by_sweep else None) for f in found]
        else:
            if by_sweep:
                raise SystemExit(f"--label sweep names runs by their sweep folder; {p} is a single run, pass its sweep folder")
            files.append(p / "results.json" if p.is_dir() else p)
            docs.append(load_results(files[-1]))
    return docs, files, sweeps


def _relabel(doc: dict[str, Any], sweep: str | None) -> dict[str, Any]:
    return doc if sweep is None else {**doc, "method": f"{doc['method']}@{sweep}"}


def expected(docs: Sequence[Mapping[str, Any]], sweeps: Sequence[Path],
             groups: Mapping[str, Sequence[str]] | None, by_sweep: bool = False) -> list[tuple[str, str, int]]:
    """Runs the report should cover: each sweep's launched runs, and every suite task for each
    (method, seed) that has results (when the suite is known); ``by_sweep`` as in `_load`."""
    runs: list[tuple[str, str, int]] = []
    for s in sweeps:
        runs += [(f"{m}@{s.name}" if by_sweep else m, t, seed) for m, t, seed in expected_runs(s) or []]
    if groups is not None:
        seen = sorted({(d["method"], d["seed"]) for d in docs}, key=str)
        runs += [(m, t, s) for m, s in seen for ts in groups.values() for t in ts]
    return list(dict.fromkeys(runs))


def _run_state(sweeps: Sequence[Path], method: str, task: str, seed: int) -> str:
    """What the folder of a missing run holds (`run_folder_state`); with ``method@sweep`` labels, in that sweep."""
    method, _, name = method.partition("@")
    folders = [s / method / task / f"seed{seed}" for s in sweeps if not name or s.name == name]
    return run_folder_state(next((f for f in folders if f.exists()), folders[0])) if folders else "-"


def missing_section(missing: Sequence[tuple[str, str, int]], docs: Sequence[Mapping[str, Any]],
                    sweeps: Sequence[Path]) -> str:
    """The missing runs with what each folder holds, and the time they need at the finished runs' pace."""
    rows = "\n".join(f"| {m} | {t} | {s} | {_run_state(sweeps, m, t, s)} |" for m, t, s in missing)
    left = time_left(missing, docs)
    est = [f"{m}: {n} x {w / 60:.0f} min = {n * w / 3600:.1f} h" if w is not None else f"{m}: {n} runs, no finished run to time"
           for m, (n, w) in left.items()]
    return ("## Missing runs\n\n| method | task | seed | state |\n|---|---|---:|---|\n" + rows + "\n\n"
            "Time they need, one run at a time, at the median wall time (training with its probes + evaluation) of "
            "the method's finished runs here, under the load those ran with: " + "; ".join(est) + ".")


def _like_for_like(docs: Sequence[Mapping[str, Any]], baseline: str) -> str:
    """Table II over the (task, seed) pairs that every method finished, when that is a strict subset."""
    common = common_runs(list(docs))
    if not common or len(common) == len(docs):
        return ""
    pairs = sorted({(d["task"], d["seed"]) for d in common}, key=str)
    listed = ", ".join(f"{t} (seed {s})" for t, s in pairs)
    return (f"## Table II on the runs every method finished (like-for-like, PARTIAL)\n\n"
            f"{len(pairs)} task/seed pairs: {listed}.\n\n{paper_table(common, baseline=baseline)}")


# --- result records: benchmarks/results/*.jsonl -> docs/results.md and the README's table -------------------
RECORDS = ROOT / "benchmarks" / "results"
RESULTS_DOC = ROOT / "docs" / "results.md"
README = ROOT / "README.md"
README_BEGIN, README_END = "<!-- results:begin -->", "<!-- results:end -->"
NAMES = {"colaflow_nowrist": "CoLA-Flow", "colaflow": "CoLA-Flow (wrist camera)", "colaflow_dp3enc": "CoLA-Flow (DP3 encoder)",
         "dp3": "DP3", "idp3": "iDP3", "flowpolicy": "Flow Policy", "vqflow": "VQ-Flow", "dp": "Diffusion Policy",
         "rdp": "RDP", "rdp_vq": "RDP (VQ)", "mp1": "MP1"}
EXECUTORS = {"paper": "the paper's (8 of each 16-action chunk, then a new chunk)",
             "ensemble": "ACT's temporal ensemble (a chunk every step, the mean of those covering it executed)"}
README_METHODS = ("colaflow_nowrist", "dp3", "flowpolicy", "vqflow")
README_COLUMNS = (  # header, study, metric, suite (latency: the measurement), benchmark (None: the Avg. column)
    ("quick suite, equal CPU time", "Quick suite at equal CPU time", "success", "quick", None),
    ("its MetaWorld tasks", "Quick suite at equal CPU time", "success", "quick", "metaworld"),
    ("quick suite, equal epochs", "Quick suite at equal epochs", "success", "quick", None),
    ("unnamed suite, equal CPU time", "Unnamed suite at equal CPU time", "success", "unnamed", None),
    ("chunk latency (ms)", "Chunk-policy latency in one process", "latency", "CPU widths", None),
    ("smoothness, equal CPU time", "Quick suite at equal CPU time", "smoothness", "quick", None),
)
COMMAND_GROUPS = {  # option groups the recorded commands share, written once at the top of docs/results.md
    "MULTIRUN": "python recipes/colaflow_offline.py -m hydra/launcher=submitit_local",
    "EQUAL_TIME": "train.budget_s=560 train.budget_clock=cpu train.curve.episodes=10 train.curve.every_s=280 "
                  "eval.num_envs=1 eval.progress=false",
    "EQUAL_EPOCHS": "train.steps.flow=null train.steps.main=null train.default_epochs=20 train.curve.episodes=10 "
                    "train.curve.every_steps=250 eval.num_envs=1 eval.progress=false",
    "CPU_UNET": "'++method.down_dims=[128,256,512]' train.steps.main=1000000",
    "SWEEP_1": "sweep.dir=SWEEP sweep.max_parallel=1 'data.dir=DATA/${task}'",
    "GRASP": "python recipes/colaflow_offline.py -m hydra/launcher=local suite=grasp",
    "ONE_LANE": "sweep.max_parallel=1 threads=1 eval.num_envs=1",
}
Arm = tuple[str, str, str]  # method, variant, executor


def load_records(folder: Path = RECORDS) -> list[dict[str, Any]]:
    """Every record of ``folder`` (default: the repository's), checked (``colaflow.eval.result_records``)."""
    return result_records.load_records(folder)


def _arm(r: Mapping[str, Any]) -> Arm:
    return r["method"], r.get("variant") or "", r.get("executor") or "paper"


def _label(arm: Arm, with_executor: bool) -> str:
    method, variant, executor = arm
    name = NAMES.get(method, method) + (f", {variant}" if variant else "")
    return name + (f", {executor} executor" if with_executor else "")


def _mean_std_n(values: Sequence[float]) -> tuple[float, float, int]:
    return float(np.mean(values)), float(np.std(values)), len(values)


def _pick(runs: Sequence[Mapping[str, Any]], agg: Mapping[str, Any] | None, key: str,
          std_key: str | None = None) -> tuple[float, float | None, int, bool] | None:
    """``(mean, std, seeds, transcribed)`` of ``key``: over the runs that have it, or the transcribed mean,
    whichever covers more seeds (the runs on a tie); None when neither has it."""
    vals = [float(r[key]) for r in runs if r.get(key) is not None]
    n_agg = len(agg["seeds"]) if agg is not None and agg.get(key) is not None else 0
    if vals and len(vals) >= n_agg:
        return (*_mean_std_n(vals), False)
    if n_agg:
        return float(agg[key]), agg.get(std_key) if std_key else None, n_agg, True
    return None


def _cell(value: tuple[float, float | None, int, bool] | None, spec: str = ".1f", of: int | None = None) -> str:
    """``mean±std`` (std over seeds when there are several), ``†`` when transcribed, ``(n)`` when the cell
    has fewer seeds than ``of``."""
    if value is None:
        return "—"
    mean, std, n, transcribed = value
    text = f"{mean:{spec}}±{std:{spec}}" if n > 1 and std is not None else f"{mean:{spec}}"
    return text + ("†" if transcribed else "") + (f" ({n})" if of is not None and n < of else "")


def _task_order(tasks: Sequence[str], suite: str | None) -> list[str]:
    order = [t for ts in suite_groups(suite).values() for t in ts] if suite and (SUITES / f"{suite}.yaml").is_file() else []
    return sorted(tasks, key=lambda t: (order.index(t) if t in order else len(order), benchmark_of(t), t))


class StudyView:
    """The records of one study, grouped by arm (method, variant, executor) and task."""

    def __init__(self, name: str, records: Sequence[Mapping[str, Any]]):
        self.name, self.records = name, list(records)
        self.runs = [r for r in self.records if r["kind"] == "run"]
        self.aggs = [r for r in self.records if r["kind"] == "aggregate"]
        self.arms: list[Arm] = list(dict.fromkeys(_arm(r) for r in self.records))
        self.controls = [a for a in self.arms if any(r.get("control") for r in self.records if _arm(r) == a)]
        self.latency_only = all(r.get("measurement") for r in self.runs) and bool(self.runs) and not self.aggs
        suites = dict.fromkeys(r.get("suite") for r in self.records if r.get("task") or r.get("scope") == "suite")
        self.suites: list[str | None] = list(suites)
        self.tasks = {s: _task_order(list(dict.fromkeys(r["task"] for r in self.records
                                                       if r.get("task") and r.get("suite") == s)), s)
                      for s in self.suites}

    def label(self, arm: Arm) -> str:
        return _label(arm, len({a[2] for a in self.arms}) > 1)

    def arm_runs(self, arm: Arm, task: str | None = None) -> list[Mapping[str, Any]]:
        return [r for r in self.runs if _arm(r) == arm and (task is None or r["task"] == task)]

    def agg(self, arm: Arm, scope: str, **match: Any) -> Mapping[str, Any] | None:
        return next((r for r in self.aggs if _arm(r) == arm and r["scope"] == scope
                     and all(r.get(k) == v for k, v in match.items())), None)

    def task_value(self, arm: Arm, task: str, key: str) -> tuple[float, float | None, int, bool] | None:
        runs = self.arm_runs(arm, task)
        return _pick(runs, self.agg(arm, "task", task=task), key, "success_std" if key == "success" else None)

    def columns(self, suite: str | None) -> list[str | None]:
        """The suite's benchmark columns, and the Table II average (None) when there are several."""
        benches = list(dict.fromkeys(benchmark_of(t) for t in self.tasks[suite]))
        benches = [b for b in BENCHMARK_NAMES if b in benches] + sorted(set(benches) - set(BENCHMARK_NAMES))
        return benches + [None] if len(benches) > 1 else benches

    def suite_success(self, arm: Arm, suite: str | None, bench: str | None) -> tuple[float, float | None, int, bool] | None:
        """Table II: per training seed the mean over each benchmark's tasks, then over the benchmarks; mean ± std
        over the seeds that have every task of the suite here. A transcribed suite mean wins when it covers more
        seeds; without either, the mean of the task cells (no std)."""
        tasks = self.tasks[suite]
        by_seed: dict[Any, dict[str, float]] = {}
        for r in self.arm_runs(arm):
            if r["task"] in tasks and r["success"] is not None:
                by_seed.setdefault(r["seed"], {})[r["task"]] = float(r["success"])
        complete = [v for _, v in sorted(by_seed.items(), key=lambda kv: str(kv[0])) if set(v) == set(tasks)]
        single = len(self.columns(suite)) == 1

        def table2(per_task: Mapping[str, float]) -> float:
            benches = [b for b in self.columns(suite) if b is not None] if bench is None else [bench]
            return float(np.mean([np.mean([v for t, v in per_task.items() if benchmark_of(t) == b]) for b in benches]))

        options = []
        if complete:
            options.append((len(complete), 2, (*_mean_std_n([table2(v) for v in complete])[:2], len(complete), False)))
        agg = next((r for r in self.aggs if _arm(r) == arm and r["scope"] == "suite" and r.get("suite") == suite
                    and (r.get("benchmark") == bench or single)), None)
        if agg is not None and agg.get("success") is not None:
            options.append((len(agg["seeds"]), 1, (agg["success"], agg.get("success_std"), len(agg["seeds"]), True)))
        cells = {t: self.task_value(arm, t, "success") for t in tasks}
        if all(cells.values()) and cells:
            n = min(c[2] for c in cells.values())
            options.append((n, 0, (table2({t: c[0] for t, c in cells.items()}), None, n, any(c[3] for c in cells.values()))))
        return max(options, key=lambda o: o[:2])[2] if options else None

    def suite_metric(self, arm: Arm, suite: str | None, key: str) -> tuple[float, float | None, int, bool] | None:
        """Mean of ``key`` over the suite's tasks (each task's mean over seeds), or the transcribed suite figure
        when that covers more seeds."""
        cells = [self.task_value(arm, t, key) for t in self.tasks[suite]]
        options = []
        if cells and all(cells):
            n = min(c[2] for c in cells)
            options.append((n, 1, (float(np.mean([c[0] for c in cells])), None, n, any(c[3] for c in cells))))
        agg = self.agg(arm, "suite", suite=suite, benchmark=None) or next(
            (r for r in self.aggs if _arm(r) == arm and r["scope"] == "suite" and r.get("suite") == suite
             and r.get(key) is not None), None)
        if agg is not None and agg.get(key) is not None:
            options.append((len(agg["seeds"]), 0, (float(agg[key]), None, len(agg["seeds"]), True)))
        return max(options, key=lambda o: o[:2])[2] if options else None

    def seeds(self, arm: Arm, suite: str | None) -> int:
        value = self.suite_success(arm, suite, None if len(self.columns(suite)) > 1 else self.columns(suite)[0])
        return value[2] if value else 0

    def paired(self, arm: Arm, control: Arm, suite: str | None = "*") -> tuple[int, float, float | None, int | None, int | None, bool] | None:
        """``(pairs, mean Δ, s.e., up, down, transcribed)`` of ``arm`` minus ``control`` over the (task, seed)
        runs both have (``suite="*"``: all of them), or the transcribed paired figure when it has more pairs."""
        base = {(r["task"], r["seed"]): r["success"] for r in self.arm_runs(control)
                if suite == "*" or r.get("suite") == suite}
        deltas = [float(r["success"]) - float(base[(r["task"], r["seed"])]) for r in self.arm_runs(arm)
                  if (r["task"], r["seed"]) in base and r["success"] is not None]
        agg = self.agg(arm, "paired", suite=None if suite == "*" else suite)
        if agg is not None and agg["pairs"] > len(deltas):
            return agg["pairs"], agg["delta"], agg.get("se"), agg.get("up"), agg.get("down"), True
        if len(deltas) < 1:
            return None
        se = float(np.std(deltas, ddof=1) / np.sqrt(len(deltas))) if len(deltas) > 1 else None
        return len(deltas), float(np.mean(deltas)), se, sum(d > 0 for d in deltas), sum(d < 0 for d in deltas), False


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], right_from: int = 1) -> str:
    """A Markdown table (GitHub's form without the outer pipes), numbers right-aligned from ``right_from``."""
    align = ["---" if i < right_from else "---:" for i in range(len(header))]
    return "\n".join(" | ".join(cells) for cells in [list(header), align, *map(list, rows)])


def _suite_name(suite: str | None) -> str:
    return f"{suite} suite" if suite else "these tasks"


def _study_head(view: StudyView) -> str:
    by_budget: dict[str, list[str]] = {}
    for arm in view.arms:
        for b in dict.fromkeys(r["budget"] for r in view.records if _arm(r) == arm):
            by_budget.setdefault(b, []).append(view.label(arm))
    common = max(by_budget, key=lambda b: len(by_budget[b]))
    budget = "; ".join([common] + [f"{' and '.join(arms)}: {b}" for b, arms in by_budget.items() if b != common])
    budget = budget.replace(", 30 demonstrations", "")
    files = ", ".join(f"`{f}`" for f in dict.fromkeys(r["file"] for r in view.records))
    if view.latency_only:
        return f"{budget[0].upper()}{budget[1:]}; {files}."
    executors = ", ".join(dict.fromkeys(a[2] for a in view.arms))
    episodes = sorted({r["n_episodes"] for r in view.records if r.get("n_episodes")})
    more = f", {'/'.join(map(str, episodes))} episodes per run" if episodes != [50] else ""
    return f"{budget[0].upper()}{budget[1:]}{more}; executor {executors}; {files}."


def _latency_table(view: StudyView) -> str:
    measurements = list(dict.fromkeys(r["measurement"] for r in view.runs))
    arms = list(dict.fromkeys((r["method"], r.get("variant") or "") for r in view.runs))
    rows = []
    for method, variant in arms:
        cells = []
        for m in measurements:
            r = next((r for r in view.runs if (r["method"], r.get("variant") or "", r["measurement"]) == (method, variant, m)), None)
            cells.append("—" if r is None else f"{r['latency_ms']:.2f}")
        rows.append([NAMES.get(method, method) + (f", {variant}" if variant else ""), *cells])
    return _table(["median ms", *measurements], rows)


def render_study(view: StudyView) -> str:
    """One study: its budget, executor and records, one table of its arms, and the commands its records name."""
    parts = [f"## {view.name}", _study_head(view), _latency_table(view) if view.latency_only else _study_table(view)]
    commands = list(dict.fromkeys(_short_command(r["command"]) for r in view.records))
    parts.append("```bash\n" + "\n".join(commands) + "\n```")
    return "\n\n".join(parts)


def _full_suites(view: StudyView) -> list[str | None]:
    """The study's suites whose every task it ran (None: tasks of no suite, averaged as they are)."""
    return [s for s in view.suites if len(view.tasks[s]) > 1 and (
        s is None or set(view.tasks[s]) == {t for ts in suite_groups(s).values() for t in ts})]


def _study_table(view: StudyView) -> str:
    """One row per arm: the suite means (Table II) of the suites the study ran whole, with latency, smoothness
    and seeds; the success per task; the seed-paired change against the control."""
    suites = [s for s in _full_suites(view)  # a suite mean only derived from the task columns would repeat them
              if any((v := view.suite_success(a, s, None if len(view.columns(s)) > 1 else view.columns(s)[0]))
                     and v[1] is not None and v[2] > 1 for a in view.arms)]
    columns = [(s, b) for s in suites for b in view.columns(s)]
    tasks = [t for s in view.suites for t in view.tasks[s]]
    control = view.controls[0] if view.controls else None
    paired_keys = ["*"] + [s for s in view.suites if len(view.suites) > 1 and control and any(
        (p := view.paired(a, control, s)) and p[0] >= 5 for a in view.arms if a != control)]
    header = ["arm"]
    for s, b in columns:
        name = "Avg." if b is None else BENCHMARK_NAMES.get(b, b)
        header.append(f"{s} {name}" if len(suites) > 1 else name)
    # in-run latency beside other jobs stays in the records; the latency study times every method in one process
    metrics = [("smoothness", "smoothness", ".4f")] if suites else []
    header += [m[0] for m in metrics]
    header += [t.removeprefix("metaworld/").removesuffix("-v3") for t in tasks]
    placing = [t for t in tasks if any(r.get("objects_placed") is not None and r["task"] == t for r in view.runs)]
    header += [f"{t.split('/')[-1]}: objects placed" for t in placing]  # a multi-object task's progress
    if control:
        header += [f"Δ{'' if k == '*' else f' {k}'} (pairs)" for k in paired_keys]
    most = {a: max((c[2] for t in tasks if (c := view.task_value(a, t, "success"))), default=0) for a in view.arms}
    rows = []
    for arm in view.arms:
        n = view.seeds(arm, suites[0]) if suites else 0
        row = [view.label(arm) + (" (control)" if arm == control else "")]
        row += [_cell(view.suite_success(arm, s, b)) for s, b in columns]
        row += [_cell(view.suite_metric(arm, suites[0], key), spec, of=n) for _, key, spec in metrics]
        row += [_cell(view.task_value(arm, t, "success"), of=most[arm]) for t in tasks]
        row += [_cell(view.task_value(arm, t, "objects_placed"), ".2f", of=most[arm]) for t in placing]
        for k in paired_keys if control else []:
            p = None if arm == control else view.paired(arm, control, k)
            row.append("—" if p is None else f"{p[1]:+.1f}{'' if p[2] is None else f'±{p[2]:.1f}'}"
                       f"{'†' if p[5] else ''} ({p[0]})")
        rows.append(row)
    drop = {i for i, h in enumerate(header) if h in {m[0] for m in metrics} and all(r[i] == "—" for r in rows)}
    return _table([h for i, h in enumerate(header) if i not in drop],
                  [[c for i, c in enumerate(r) if i not in drop] for r in rows])


def _is_program(group: str) -> bool:
    """A group that starts a command (a string variable) rather than a list of options (an array)."""
    return group.startswith("python ")


def _short_command(command: str) -> str:
    """``command`` with the option groups of `COMMAND_GROUPS` written as their variables."""
    for name, text in COMMAND_GROUPS.items():
        command = command.replace(text, f"${name}" if _is_program(text) else f'"${{{name}[@]}}"')
    return command


RESULTS_INTRO = """# Results

Rendered by `python recipes/report.py --render` from the records in `benchmarks/results/` (one JSON object per
run, added by `--add-records STUDY`); `tests/test_report.py` fails when this page is out of date. What the tables
show and rule out: [findings.md](findings.md).

One row per arm. Suite columns are the paper's Table II (per training seed the mean success, %, over each
benchmark's tasks, then over the benchmarks; mean±std over seeds); task columns: success, mean±std over seeds;
(n): n seeds only. Δ: seed-paired change in points against the control, ± its standard error (pairs).
Smoothness: lower is smoother. †: transcribed from an earlier table without its per-run numbers. Executors:
`paper`, 8 actions of each 16-step chunk; `ensemble`, a chunk every step and the mean of those covering it.
Every run: one torch thread of a shared 2-core CPU, 30 demonstrations, 50 episodes. In commands T and S are the
record's task and seed, DATA, SWEEP and OUT folders, with these option groups:

```bash
""" + "\n".join(f"{k}=\"{v}\"" if _is_program(v) else f"{k}=({v})" for k, v in COMMAND_GROUPS.items()) + "\n```"


def render_results(records: Sequence[Mapping[str, Any]]) -> str:
    """docs/results.md: every study of the records, in file order."""
    studies = dict.fromkeys(r["study"] for r in records)
    views = [StudyView(s, [r for r in records if r["study"] == s]) for s in studies]
    return "\n\n".join([RESULTS_INTRO, *map(render_study, views)]) + "\n"


def _anchor(heading: str) -> str:
    """GitHub's anchor of a heading."""
    return re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")


def render_readme_table(records: Sequence[Mapping[str, Any]]) -> str:
    """The README's table: the four methods' suite means, latency and smoothness, each column linked to its study."""
    views = {s: StudyView(s, [r for r in records if r["study"] == s]) for s in dict.fromkeys(r["study"] for r in records)}
    header = ["method"]
    for title, study, *_ in README_COLUMNS:
        if study not in views:
            raise SystemExit(f"the README's column {title!r} needs the study {study!r}, which no record names")
        header.append(f"[{title}](docs/results.md#{_anchor(study)})")
    rows = []
    for method in README_METHODS:
        row = [NAMES[method]]
        for _, study, metric, suite, bench in README_COLUMNS:
            view, arm = views[study], (method, "", "paper")
            if metric == "latency":
                r = next((r for r in view.runs if r["method"] == method and not r.get("variant")
                          and r.get("measurement") == suite), None)
                row.append("—" if r is None else f"{r['latency_ms']:.2f}")
            elif arm not in view.arms:
                row.append("—")
            elif metric == "success":
                row.append(_cell(view.suite_success(arm, suite, bench)))
            else:
                row.append(_cell(view.suite_metric(arm, suite, metric), ".4f"))
        rows.append(row)
    budgets: dict[str, list[str]] = {}
    for title, study, metric, *_ in README_COLUMNS:
        if metric == "success":
            budgets.setdefault(views[study].records[0]["budget"], []).append(title)
    held = "; ".join(f"{', '.join(titles)}: {budget}" for budget, titles in budgets.items())
    latency = views["Chunk-policy latency in one process"].records[0]["budget"]
    return (_table(header, rows) + "\n\nSuccess (%) over 50 seeded episodes, mean±std over three training seeds "
            "(quick suite: the mean of Adroit and MetaWorld, as the paper's Table II); †: transcribed without its "
            f"per-run numbers. {held}; every method with the paper's executor and one torch thread of a 2-core CPU. "
            f"Latency: {latency}; the baselines' UNets at a quarter of their papers' widths. Smoothness: lower is "
            "smoother.")


def readme_with_table(readme: str, table: str) -> str:
    """``readme`` with the block between the results markers replaced by ``table``."""
    head, sep, rest = readme.partition(README_BEGIN)
    _, sep2, tail = rest.partition(README_END)
    if not sep or not sep2:
        raise SystemExit(f"README.md has no {README_BEGIN} ... {README_END} block for the results table; add the two markers")
    return f"{head}{README_BEGIN}\n{table}\n{README_END}{tail}"


def render_docs(folder: Path = RECORDS, check: bool = False) -> list[Path]:
    """Write docs/results.md and the README's table from the records (``check``: write nothing, return the
    files that differ from what the records render)."""
    records = load_records(folder)
    if not records:
        raise SystemExit(f"no result records in {folder}; add a sweep with --add-records")
    wanted = {RESULTS_DOC: render_results(records),
              README: readme_with_table(README.read_text(), render_readme_table(records))}
    stale = [p for p, text in wanted.items() if not p.is_file() or p.read_text() != text]
    if not check:
        for p in stale:
            p.write_text(wanted[p])
    return stale


def transcription_mismatches(records: Sequence[Mapping[str, Any]], tol: float = 0.051) -> list[str]:
    """Where a transcribed mean and the per-run records it summarises both exist with the same seeds, the
    places they disagree by more than the tables' rounding: a check on the transcription."""
    bad = []
    for study in dict.fromkeys(r["study"] for r in records):
        view = StudyView(study, [r for r in records if r["study"] == study])
        for agg in view.aggs:
            arm = _arm(agg)
            if agg["scope"] == "task" and agg.get("success") is not None:
                runs = [r["success"] for r in view.arm_runs(arm, agg["task"]) if r["success"] is not None]
                if len(runs) == len(agg["seeds"]):
                    mean, std, _ = _mean_std_n(runs)
                    if abs(mean - agg["success"]) > tol or abs(std - (agg.get("success_std") or 0.0)) > tol:
                        bad.append(f"{study}: {_label(arm, True)} {agg['task']}: runs {mean:.2f} ± {std:.2f}, "
                                   f"transcribed {agg['success']} ± {agg.get('success_std')}")
            elif agg["scope"] == "suite" and agg.get("success") is not None:
                aggs = [a for a in view.aggs if a is not agg]
                computed = StudyView(study, [r for r in view.records if r not in aggs and r is not agg])
                value = computed.suite_success(arm, agg.get("suite"), agg.get("benchmark"))
                if value and not value[3] and value[2] == len(agg["seeds"]) and (
                        abs(value[0] - agg["success"]) > tol or abs((value[1] or 0) - (agg.get("success_std") or 0)) > tol):
                    bad.append(f"{study}: {_label(arm, True)} {agg.get('suite')} {agg.get('benchmark') or 'Avg.'}: runs "
                               f"{value[0]:.2f} ± {value[1]:.2f}, transcribed {agg['success']} ± {agg.get('success_std')}")
            elif agg["scope"] == "paired" and view.controls:
                computed = StudyView(study, [r for r in view.records if r is not agg])
                p = computed.paired(arm, view.controls[0], agg.get("suite") or "*")
                if p and not p[5] and p[0] == agg["pairs"] and abs(p[1] - agg["delta"]) > tol:
                    bad.append(f"{study}: {_label(arm, True)} paired: runs {p[1]:+.2f}, transcribed {agg['delta']:+.2f}")
    return bad


# --- a finished sweep -> records ------------------------------------------------------------------------------
def executor_of(config: Mapping[str, Any]) -> str:
    """``paper`` (8 actions of one chunk), ``ensemble`` (re-plan every step, plain mean) or the settings in words."""
    executor = run_executor(config)  # older results name it env.n_action_steps / env.temporal_ensemble
    every, ensemble = executor.replan_interval, executor.temporal_ensemble
    if ensemble is None:
        return "paper" if every == 8 else f"one chunk, re-plan every {every} steps"
    return "ensemble" if (every, ensemble) == (1, 0) else f"temporal ensemble (coefficient {ensemble}), re-plan every {every}"


def budget_of(config: Mapping[str, Any], stages: Sequence[str] | None = None) -> str:
    """What a run's training was held to, in words; ``stages``: the stages its method trained (the others' step
    counts in the config do not apply), None to name every stage the config sets."""
    t = config.get("train") or {}
    steps = {k: v for k, v in (t.get("steps") or {}).items() if stages is None or k in stages}
    if t.get("budget_s"):
        clock = "process-CPU" if t.get("budget_clock") == "cpu" else "wall-clock"
        held = f"{t['budget_s']:g} {clock} seconds of training per run"
    elif steps.get("flow") is None and steps.get("main") is None:
        held = f"{t.get('default_epochs')} epochs of the policy stage"
    else:
        held = " + ".join(f"{v} {k} steps" for k, v in steps.items() if v is not None)
    episodes = (config.get("data") or {}).get("episodes")
    return held + (f", {episodes} demonstrations" if episodes else "")


def launch_commands(sweep: Path) -> dict[tuple[str, str, int], str]:
    """``(method, task, seed) -> command`` from the sweep's launches (``launches/`` and ``multirun.yaml``)."""
    commands: dict[tuple[str, str, int], str] = {}
    for path in sorted((sweep / LAUNCHES).glob("*.yaml")) + [sweep / "multirun.yaml"]:
        if not path.is_file():
            continue
        overrides, jobs = launch_jobs(path)  # the command line's text, nothing resolved (no environment read)
        command = "python recipes/colaflow_offline.py -m " + " ".join(shlex.quote(o) for o in overrides)
        for key, _ in jobs:
            commands.setdefault(key, command)
    return commands


def trained_stages(train_summary: Mapping[str, Any], method_cfg: Mapping[str, Any] | None = None) -> list[str] | None:
    """The stages a run trained (``<stage>/steps_run`` of its train summary); for a run that records none (an
    evaluation of another run's checkpoint) the stages of its method, None when that is unknown too."""
    stages = [k.split("/")[0] for k in train_summary if k.endswith("/steps_run")]
    if stages or not method_cfg:
        return stages or None
    try:
        return list(method_class(registry_id(method_cfg)).stages)
    except ValueError:  # a method id the registry does not know
        return None


def record_of(doc: Mapping[str, Any], *, study: str, command: str, code: str, source: str,
              variant: str | None = None, control: bool = False) -> dict[str, Any]:
    """The record of one results document (a method label ``method+x`` gives the variant ``x``)."""
    method, _, suffix = str(doc["method"]).partition("+")
    config = doc.get("config") or {}
    agg, ts = doc["aggregated"], doc.get("train_summary") or {}

    def summary(name: str) -> float | None:
        v = ts.get(name, ts.get(f"flow/{name}", ts.get(f"main/{name}")))
        return None if v is None else float(v)

    record = {"kind": "run", "study": study, "method": method, "variant": variant if variant is not None else suffix,
              "executor": executor_of(config), "task": doc["task"], "suite": (config.get("suite") or {}).get("name"),
              "seed": doc["seed"], "n_episodes": doc["n_episodes"], "success": agg["pc_success"],
              "latency_ms": agg.get("latency_ms_median"), "smoothness": agg.get("smoothness_mean"),
              "objects_placed": agg.get("objects_placed_mean"),
              "budget": budget_of(config, trained_stages(ts, config.get("method"))), "policy_epochs": summary("epochs_run"), "train_cpu_s": summary("train_cpu_s"),
              "code": code, "command": command, "source": source, "config_hash": config_hash(config)}
    if control:
        record["control"] = True
    return {k: v for k, v in record.items() if v is not None or k in ("seed", "success")}


def _one_arm(path: Path, files: Sequence[Path], docs: Sequence[Mapping[str, Any]]) -> None:
    """Refuse a folder whose results mix training runs and re-evaluations (``<method>+<label>``, e.g. a run's
    ``eval_euler4/``): one ``--variant`` would name both arms."""
    labels: dict[str, Path] = {}
    for f, doc in zip(files, docs, strict=True):
        labels.setdefault(str(doc["method"]).partition("+")[2], f)
    if len(labels) > 1:
        found = ", ".join(f"'{label or 'the training run'}' ({f})" for label, f in labels.items())
        raise SystemExit(f"{path} holds evaluations of different arms: {found}; one --variant cannot name them all, "
                         "so add each arm's results.json files apart, each with its own --variant")


def add_records(paths: Sequence[str], study: str, folder: Path = RECORDS, *, command: str | None = None,
                code: str | None = None, variant: str | None = None, control: bool = False) -> tuple[Path, int, int]:
    """Append the finished runs under ``paths`` (sweep folders or results files) to the study's records file;
    returns the file, the records added and the runs skipped as already recorded (same method, task, seed and
    config hash)."""
    if not study.strip():
        raise SystemExit("--add-records needs the study's name (its heading in docs/results.md)")
    records = load_records(folder) if folder.is_dir() else []
    seen = {(r["method"], r.get("variant") or "", r["task"], r["seed"], r["config_hash"])
            for r in records if r["study"] == study and r["kind"] == "run"}
    code = code or git_head(ROOT, "pass --code SHA")
    new: list[dict[str, Any]] = []
    skipped = 0
    for p in map(Path, paths):
        files = find_results(p) if p.is_dir() else [p]
        if not files:
            raise SystemExit(f"{p} holds no results.json; pass a finished sweep folder or results files")
        launches = launch_commands(p) if p.is_dir() else {}
        docs = [load_results(f) for f in files]
        _one_arm(p, files, docs)
        for f, doc in zip(files, docs, strict=True):
            base = str(doc["method"]).partition("+")[0]
            cmd = command or launches.get((base, doc["task"], doc["seed"]))
            if cmd is None:
                raise SystemExit(f"no launch of {p} ran {doc['method']} {doc['task']} seed {doc['seed']} ({f}); "
                                 "pass the command that made it with --command")
            where = f"{p.name}/{f.relative_to(p)}" if p.is_dir() else f.name
            r = record_of(doc, study=study, command=cmd, code=code, variant=variant, control=control,
                          source=f"the results.json of {where}, added by recipes/report.py --add-records")
            key = (r["method"], r["variant"], r["task"], r["seed"], r["config_hash"])
            if key in seen:
                skipped += 1
                continue
            seen.add(key)
            new.append(r)
    path = append_records(folder, study, new, records)
    return path, len(new), skipped


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", nargs="*", help="results.json files, folders holding one, or sweep folders")
    parser.add_argument("--out", default=None, help="folder for the report (default: <sweep>/report or outputs/report)")
    parser.add_argument("--baseline", default="dp3", help="method the Δ columns compare against (default dp3)")
    parser.add_argument("--suite", default=None, help="suite whose groups to use (default: from the runs' config)")
    parser.add_argument("--label", choices=("method", "sweep"), default="method",
                        help="name runs by method id, or by <method>@<sweep folder> (ablations of one method)")
    parser.add_argument("--paired", default=None, metavar="LABEL",
                        help="add seed-paired differences against this method (or method@sweep) label")
    records = parser.add_argument_group("result records (benchmarks/results/)")
    records.add_argument("--add-records", metavar="STUDY", default=None,
                         help="append the finished runs as records of STUDY (a heading of docs/results.md) and stop")
    records.add_argument("--records", type=Path, default=RECORDS, help="records folder (default benchmarks/results)")
    records.add_argument("--command", default=None, help="the command that made the runs (default: from the sweep's launches)")
    records.add_argument("--code", default=None, help="code version of the runs (default: git HEAD)")
    records.add_argument("--variant", default=None, help="what the runs change against the method's default (words)")
    records.add_argument("--control", action="store_true", help="the runs are the study's control (seed-paired differences)")
    records.add_argument("--render", action="store_true", help="write docs/results.md and the README's table from the records")
    records.add_argument("--check", action="store_true", help="with --render: write nothing, exit 1 if either is out of date")
    args = parser.parse_args(argv)

    if args.render:
        stale = render_docs(args.records, check=args.check)
        if args.check and stale:
            raise SystemExit(f"out of date with the records: {', '.join(p.name for p in stale)}; run "
                             "python recipes/report.py --render")
        where = args.records.resolve()
        where = where.relative_to(ROOT) if where.is_relative_to(ROOT) else where
        print(f"{'checked' if args.check else 'rendered'} {RESULTS_DOC.relative_to(ROOT)} and the table of "
              f"{README.relative_to(ROOT)} from {where}" + (f" ({len(stale)} changed)" if not args.check else ""))
        return ""
    if not args.results:
        parser.error("pass results files or sweep folders (or --render)")
    if args.add_records is not None:
        path, added, skipped = add_records(args.results, args.add_records, args.records, command=args.command,
                                           code=args.code, variant=args.variant, control=args.control)
        print(f"{path}: {added} records added, {skipped} runs already recorded; "
              "render the docs with python recipes/report.py --render")
        return ""

    docs, files, sweeps = _load(args.results, by_sweep=args.label == "sweep")
    if args.label == "sweep" and len({s.name for s in sweeps}) < len(sweeps):
        raise SystemExit("--label sweep needs sweep folders with different names; "
                         f"got {', '.join(map(str, sweeps))}")
    if not docs:
        raise SystemExit(f"no finished runs under {', '.join(args.results)} yet; nothing to tabulate")
    try:
        paired = paired_table(docs, args.paired) if args.paired else ""
    except ValueError as e:
        raise SystemExit(f"--paired: {e}; pass one of those labels (with --label sweep: method@sweep folder)") from None
    groups, suite = _groups(docs, args.suite)
    want = expected(docs, sweeps, groups if suite else None, by_sweep=args.label == "sweep")
    missing = missing_runs(want, docs)
    out = Path(args.out) if args.out else (sweeps[0] / "report" if len(sweeps) == 1 else Path("outputs/report"))
    out.mkdir(parents=True, exist_ok=True)

    table = paper_table(docs, baseline=args.baseline)
    groups_present = {g: t for g, t in groups.items() if any(d["task"] in t for d in docs)}
    status = (f"**PARTIAL**: {len(missing)} of {len(want)} expected runs are missing (listed at the end); "
              "the tables average the finished runs only." if missing
              else f"Complete: all {len(want)} expected runs are here." if want else "")
    png = plot_report(group_stats(docs), out / "report.png")
    smooth_png = plot_group_bars(seed_group_stats(docs, groups_present, "smoothness_mean"), out / "smoothness.png",
                                 ylabel="smoothness (lower is smoother)", group_names=GROUP_NAMES,
                                 title="Trajectory smoothness per suite group" + (" (PARTIAL)" if missing else ""))
    group_of = {t: g for g, ts in groups.items() for t in ts}
    tag = " (PARTIAL)" if missing else ""
    sections = [
        f"# Evaluation report{': suite ' + suite if suite else ''}{tag}",
        status,
        f"## Table II (the paper's layout){tag}\n\nSuccess (%) per benchmark: per training seed the mean over "
        "its tasks, then mean ± std over seeds; Avg. averages the benchmarks; Avg. Time is the mean "
        f"per-run median chunk-policy latency; Δ against {args.baseline}.\n\n{table}",
        _like_for_like(docs, args.baseline) if missing else "",
        f"## Success per suite group{tag}\n\nMetaWorld grouped as DP3 groups it; mean ± std over seeds "
        f"(tasks per group in brackets).\n\n{group_table(docs, groups_present)}",
        f"## Smoothness per suite group{tag}\n\n{group_table(docs, groups_present, 'smoothness_mean', '.4f')}"
        f"\n\n![smoothness per group]({smooth_png.name})",
        f"## Per task{tag}\n\n{task_table(docs, group_of)}\n\n![success, latency and smoothness]({png.name})",
    ]
    if paired:
        sections.append(f"## Seed-paired against {args.paired}{tag}\n\nPer task and training seed, "
                        "the run's success minus the baseline's with the same seed (both finished).\n\n" + paired)
    if missing:
        sections.append(missing_section(missing, docs, sweeps))
    listed = "\n".join(f"- `{p}`" for p in files) if len(files) <= 40 else f"{len(files)} results files under " + \
        ", ".join(f"`{s}`" for s in sweeps)
    sections.append(f"Results files:\n{listed}")
    (out / "report.md").write_text("\n\n".join(s for s in sections if s) + "\n")
    print(status or f"{len(docs)} runs")
    print(table)
    if paired:
        print(paired)
    print(f"wrote {out / 'report.md'}, {png}, {smooth_png}")
    return table


if __name__ == "__main__":
    main()

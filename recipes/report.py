"""Tabulate evaluations: the paper's Table II, success per suite group, a per-task table, figures.

    python recipes/report.py outputs/sweeps/quick                       # a sweep folder (docs/benchmarks.md)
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
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from colaflow.eval.plots import plot_group_bars, plot_report
from colaflow.eval.results import (
    GROUP_NAMES,
    benchmark_of,
    common_runs,
    group_stats,
    group_table,
    load_results,
    paired_table,
    paper_table,
    seed_group_stats,
    task_table,
)
from colaflow.eval.sweep import expected_runs, find_results, missing_runs, time_left
from colaflow.training.run_folder import run_folder_state

SUITES = Path(__file__).resolve().parent / "configs" / "suite"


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


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", nargs="+", help="results.json files, folders holding one, or sweep folders")
    parser.add_argument("--out", default=None, help="folder for the report (default: <sweep>/report or outputs/report)")
    parser.add_argument("--baseline", default="dp3", help="method the Δ columns compare against (default dp3)")
    parser.add_argument("--suite", default=None, help="suite whose groups to use (default: from the runs' config)")
    parser.add_argument("--label", choices=("method", "sweep"), default="method",
                        help="name runs by method id, or by <method>@<sweep folder> (ablations of one method)")
    parser.add_argument("--paired", default=None, metavar="LABEL",
                        help="add seed-paired differences against this method (or method@sweep) label")
    args = parser.parse_args(argv)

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

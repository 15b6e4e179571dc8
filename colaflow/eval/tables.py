"""The tables read off ``results.json`` documents (``colaflow.eval.results``): the one-line summary and
small table printed after an evaluation, and across runs the paper's table (Table II), the suite-group,
per-task and seed-paired tables with the per-seed statistics they rest on (``recipes/report.py``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


def _fmt(x: float | None, spec: str = ".1f") -> str:
    return "n/a" if x is None else format(x, spec)


def _pct(x: float | None) -> str:
    return "n/a (no ActionClip stage)" if x is None else f"{100.0 * x:.2f} %"


def _held(a: Mapping[str, Any]) -> str:
    """Held chunks, the episodes with one and the successes among them ('n/a' for files written before)."""
    if a.get("held_chunks") is None:
        return "n/a"
    return f"{a['held_chunks']} in {a['held_episodes']} episodes, {a['held_successes']} of them successes"


def summary_line(doc: Mapping[str, Any]) -> str:
    """One line: method, task, success, latency, smoothness, time."""
    a = doc["aggregated"]
    return (
        f"{doc['method']} on {doc['task']} (seed {doc['seed']}): success {_fmt(a['pc_success'])}% "
        f"over {doc['n_episodes']} episodes | latency median {_fmt(a['latency_ms_median'], '.2f')} ms, "
        f"p95 {_fmt(a['latency_ms_p95'], '.2f')} ms | smoothness mean {_fmt(a['smoothness_mean'], '.4f')}, "
        f"max {_fmt(a['smoothness_max'], '.4f')} | {_fmt(a['eval_s'])} s"
    )


def summary_table(doc: Mapping[str, Any]) -> str:
    """A small aligned table of the aggregated figures."""
    a = doc["aggregated"]
    rows = [
        ("success", f"{_fmt(a['pc_success'])} %  ({doc['n_episodes']} episodes)"),
        (
            "latency median / p95",
            f"{_fmt(a['latency_ms_median'], '.2f')} / {_fmt(a['latency_ms_p95'], '.2f')} ms",
        ),
        (
            "pcd preprocessing median / p95",
            f"{_fmt(a.get('pcd_latency_ms_median'), '.2f')} / {_fmt(a.get('pcd_latency_ms_p95'), '.2f')} ms",
        ),
        (
            "smoothness mean / max",
            f"{_fmt(a['smoothness_mean'], '.4f')} / {_fmt(a['smoothness_max'], '.4f')}",
        ),
        (
            "S_jerk / S_freq mean",
            f"{_fmt(a.get('s_jerk_mean'), '.4f')} / {_fmt(a.get('s_freq_mean'), '.4f')}",
        ),
        ("mean sq. jerk (env units/s^3)^2", _fmt(a.get("jerk_phys_mean"), ".3g")),
        ("steps mean", _fmt(a.get("steps_mean"))),
        ("actions clipped to the spec", _pct(a.get("action_clip_fraction"))),
        ("non-finite chunks held", _held(a)),
        ("objects placed mean", _fmt(a.get("objects_placed_mean"), ".2f")),
        ("protective stops / other failures", f"{a.get('protective_stops', 'n/a')} / {a.get('failures_other', 'n/a')}"),
        ("threads", str(doc.get("settings", {}).get("threads", "n/a"))),
        ("eval time", f"{_fmt(a['eval_s'])} s"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k.ljust(width)}  {v}" for k, v in rows)


# --- several results files: grouping and the paper's table --------------------------------------
BENCHMARK_NAMES = {"adroit": "Adroit", "metaworld": "MetaWorld"}
REPORT_METRICS = ("pc_success", "latency_ms_median", "smoothness_mean", "pcd_latency_ms_median")


def benchmark_of(task: str) -> str:
    """The suite of a task name (``metaworld/reach-v3`` -> ``metaworld``)."""
    return task.split("/", 1)[0]


def _check_unique(docs: list[Mapping[str, Any]]) -> None:
    seen: set[tuple[str, str, Any]] = set()
    for d in docs:
        key = (d["method"], d["task"], d["seed"])
        if key in seen:
            raise ValueError(
                f"two results files for method={key[0]!r} task={key[1]!r} seed={key[2]!r}; pass each once"
            )
        seen.add(key)


def common_runs(docs: list[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """The runs whose (task, seed) every method present has finished: the like-for-like subset of a
    partial sweep (averages over different task sets are not comparable)."""
    methods = {d["method"] for d in docs}
    done: dict[tuple[str, Any], set[str]] = {}
    for d in docs:
        done.setdefault((d["task"], d["seed"]), set()).add(d["method"])
    return [d for d in docs if done[(d["task"], d["seed"])] == methods]


def incomplete_seeds(
    runs: list[Mapping[str, Any]], tasks: Sequence[str] | set[str] | None = None
) -> dict[Any, tuple[int, int]]:
    """``{seed: (tasks it finished, tasks the method has)}`` for the seeds of one method's ``runs`` that lack some
    of the ``tasks`` (default: all of theirs) another of its seeds finished: a mean over such a seed's tasks is a
    mean over other tasks, so the seed averages (`paper_table`, `seed_group_stats`) leave it out and the report
    names it."""
    wanted = None if tasks is None else set(tasks)
    have: dict[Any, set[str]] = {}
    for d in runs:
        if wanted is None or d["task"] in wanted:
            have.setdefault(d["seed"], set()).add(d["task"])
    union = set().union(*have.values()) if have else set()
    return {seed: (len(t), len(union)) for seed, t in sorted(have.items(), key=lambda kv: str(kv[0]))
            if t != union}


def _mean_std(values: list[float]) -> tuple[float | None, float | None]:
    v = [x for x in values if x is not None]
    if not v:
        return None, None
    return float(np.mean(v)), float(np.std(v))


def group_stats(
    docs: list[Mapping[str, Any]],
) -> dict[tuple[str, str], dict[str, tuple[float | None, float | None]]]:
    """``{(method, task): {metric: (mean, std over training seeds)}}`` for `REPORT_METRICS`."""
    _check_unique(docs)
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for d in docs:
        groups.setdefault((d["method"], d["task"]), []).append(d)
    return {
        key: {m: _mean_std([d["aggregated"].get(m) for d in ds]) for m in REPORT_METRICS}
        for key, ds in sorted(groups.items())
    }


def _pm(mean: float | None, std: float | None, n: int, spec: str = ".1f") -> str:
    if mean is None:
        return "—"
    return f"{mean:{spec}} ± {std:{spec}}" if n > 1 else f"{mean:{spec}}"


def paper_table(docs: list[Mapping[str, Any]], baseline: str = "dp3") -> str:
    """Markdown table in the paper's format (Table II), one row per method.

    Success per benchmark: for each training seed the mean success over that benchmark's tasks,
    then mean ± std (population) over seeds. Avg.: per seed the mean of the benchmark means, then
    mean ± std. A seed missing a task the method has from another seed is left out of the means
    that task belongs to (`incomplete_seeds`; a line below the table names it). Δ columns are
    against ``baseline`` (— when it is absent). Avg. time: mean of the per-run median chunk
    latency; smoothness: mean of the per-run mean score (both over the seeds in Avg.). Seeds: the seeds in Avg.
    """
    _check_unique(docs)
    if not docs:
        raise ValueError("no results to tabulate")
    present = {benchmark_of(d["task"]) for d in docs}
    suites = [s for s in BENCHMARK_NAMES if s in present] + sorted(present - set(BENCHMARK_NAMES))
    rows: dict[str, dict[str, Any]] = {}
    left: dict[str, dict[Any, tuple[int, int]]] = {}
    for method in sorted({d["method"] for d in docs}):
        mine = [d for d in docs if d["method"] == method]
        seeds = sorted({d["seed"] for d in mine}, key=str)
        left[method] = incomplete_seeds(mine)
        in_suite = {s: [d for d in mine if benchmark_of(d["task"]) == s] for s in suites}
        skip = {s: incomplete_seeds(in_suite[s]) for s in suites}
        per_suite: dict[str, list[float]] = {s: [] for s in suites}
        avg: list[float] = []
        for seed in seeds:
            means = []
            for s in suites:
                if seed in skip[s]:
                    continue
                vals = [d["aggregated"]["pc_success"] for d in in_suite[s] if d["seed"] == seed]
                if vals:
                    per_suite[s].append(float(np.mean(vals)))
                    means.append(float(np.mean(vals)))
            if seed not in left[method]:
                avg.append(float(np.mean(means)))
        counted = [d for d in mine if d["seed"] not in left[method]]
        lat = [d["aggregated"]["latency_ms_median"] for d in counted]
        smooth = [d["aggregated"]["smoothness_mean"] for d in counted]
        rows[method] = {
            "suites": {s: (_mean_std(per_suite[s]), len(per_suite[s])) for s in suites},
            "avg": (_mean_std(avg), len(avg)),
            "time": _mean_std(lat)[0],
            "smooth": _mean_std(smooth)[0],
            "n_seeds": len(avg),
        }
    base = rows.get(baseline)
    header = [
        "Method",
        *[f"Success in {BENCHMARK_NAMES.get(s, s)} (%)" for s in suites],
        "Avg. Success (%)",
        f"Δ Success vs {baseline}",
        "Avg. Time (ms)",
        f"Δ Time vs {baseline} (ms)",
        "Avg. Smoothness",
        "Seeds",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for method, r in rows.items():
        (avg_m, avg_s), n_avg = r["avg"]
        d_succ = (
            "—"
            if base is None or base["avg"][0][0] is None or avg_m is None
            else f"{avg_m - base['avg'][0][0]:+.1f}"
        )
        d_time = (
            "—"
            if base is None or base["time"] is None or r["time"] is None
            else f"{r['time'] - base['time']:+.1f}"
        )
        cells = [
            method,
            *[_pm(*r["suites"][s][0], r["suites"][s][1]) for s in suites],
            _pm(avg_m, avg_s, n_avg),
            d_succ,
            "—" if r["time"] is None else f"{r['time']:.1f}",
            d_time,
            "—" if r["smooth"] is None else f"{r['smooth']:.4f}",
            str(r["n_seeds"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    parts = [f"{m} seed {seed} ({k} of {n} tasks)" for m, seeds in left.items() for seed, (k, n) in seeds.items()]
    note = f"Left out of the means (PARTIAL seeds, not every task finished): {', '.join(parts)}." if parts else ""
    return "\n".join(lines) + (f"\n\n{note}" if note else "")


# --- suite groups (Adroit; MetaWorld easy / medium / hard / very hard as DP3 groups them) ----------
GROUP_NAMES = {
    "adroit": "Adroit",
    "metaworld_easy": "MetaWorld easy",
    "metaworld_medium": "MetaWorld medium",
    "metaworld_hard": "MetaWorld hard",
    "metaworld_very_hard": "MetaWorld very hard",
}


def seed_group_stats(
    docs: list[Mapping[str, Any]], groups: Mapping[str, Sequence[str]], metric: str = "pc_success"
) -> dict[str, dict[str, tuple[float | None, float | None, int]]]:
    """``{method: {group: (mean, std, n_seeds)}}``: per training seed the mean of ``metric`` over the
    group's tasks, then mean ± std (population) over seeds, as `paper_table` does; a seed missing one of
    the group's tasks that another seed of the method finished is left out (`incomplete_seeds`)."""
    _check_unique(docs)
    out: dict[str, dict[str, tuple[float | None, float | None, int]]] = {}
    for method in sorted({d["method"] for d in docs}):
        out[method] = {}
        mine = [d for d in docs if d["method"] == method]
        for group, tasks in groups.items():
            wanted, skip = set(tasks), incomplete_seeds(mine, tasks)
            by_seed: dict[Any, list[float]] = {}
            for d in mine:
                v = d["aggregated"].get(metric)
                if d["task"] in wanted and d["seed"] not in skip and v is not None:
                    by_seed.setdefault(d["seed"], []).append(float(v))
            means = [float(np.mean(v)) for _, v in sorted(by_seed.items(), key=lambda kv: str(kv[0]))]
            out[method][group] = (*_mean_std(means), len(means))
    return out


def group_table(
    docs: list[Mapping[str, Any]], groups: Mapping[str, Sequence[str]], metric: str = "pc_success",
    spec: str = ".1f",
) -> str:
    """Markdown table: one row per method, one column per suite group (mean ± std over seeds); a line below
    names the seeds a group's mean left out (`incomplete_seeds`)."""
    stats = seed_group_stats(docs, groups, metric)
    header = ["Method", *[f"{GROUP_NAMES.get(g, g)} ({len(t)})" for g, t in groups.items()], "Seeds"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    skipped = []
    for method, row in stats.items():
        mine = [d for d in docs if d["method"] == method]
        seeds = len({d["seed"] for d in mine})
        cells = [_pm(m, s, n, spec) for m, s, n in row.values()]
        lines.append("| " + " | ".join([method, *cells, str(seeds)]) + " |")
        skipped += [f"{method} seed {seed} from {GROUP_NAMES.get(g, g)} ({k} of {n} tasks)"
                    for g, tasks in groups.items() for seed, (k, n) in incomplete_seeds(mine, tasks).items()]
    note = f"Left out (PARTIAL seeds, not every task of the group finished): {', '.join(skipped)}." if skipped else ""
    return "\n".join(lines) + (f"\n\n{note}" if note else "")


def task_table(docs: list[Mapping[str, Any]], group_of: Mapping[str, str] | None = None) -> str:
    """Markdown table per task and method: success, latency and smoothness (mean ± std over seeds), each seed's
    success (a partial sweep's seeds are read one by one), and the training each run had (mean epochs of its
    policy stage, mean training CPU seconds)."""
    stats = group_stats(docs)
    group_of = dict(group_of or {})
    order = list(GROUP_NAMES) + sorted(set(group_of.values()) - set(GROUP_NAMES))
    runs: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for d in docs:
        runs.setdefault((d["method"], d["task"]), []).append(d)

    def rank(key: tuple[str, str]) -> tuple:
        g = group_of.get(key[1], benchmark_of(key[1]))
        return (order.index(g) if g in order else len(order), key[1], key[0])

    def mean_of(key: tuple[str, str], name: str, spec: str) -> str:
        """Mean over the runs that recorded ``name`` (what an equal-epoch or equal-time comparison holds fixed)."""
        vals = [v for v in (_summary_value(d, name) for d in runs[key]) if v is not None]
        return _fmt(float(np.mean(vals)) if vals else None, spec)

    def per_seed(key: tuple[str, str]) -> str:
        by_seed = sorted(runs[key], key=lambda d: str(d["seed"]))
        return " / ".join(f"{d['seed']}: {float(d['aggregated']['pc_success']):.0f}" for d in by_seed)

    lines = ["| task | group | method | success (%) | per seed (%) | latency median (ms) | smoothness | "
             "policy-stage epochs | training CPU s | seeds |", "|---|---|---|---:|---|---:|---:|---:|---:|---:|"]
    for key in sorted(stats, key=rank):
        s, n = stats[key], len({d["seed"] for d in runs[key]})
        group = GROUP_NAMES.get(group_of.get(key[1], ""), group_of.get(key[1], benchmark_of(key[1])))
        lines.append(
            f"| {key[1]} | {group} | {key[0]} | {_pm(*s['pc_success'], n)} | {per_seed(key)} | "
            f"{_pm(*s['latency_ms_median'], n, '.2f')} | {_pm(*s['smoothness_mean'], n, '.4f')} | "
            f"{mean_of(key, 'epochs_run', '.1f')} | {mean_of(key, 'train_cpu_s', '.0f')} | {n} |"
        )
    return "\n".join(lines)


def _summary_value(doc: Mapping[str, Any], name: str) -> float | None:
    """``name`` from the run's ``train_summary``: a run-wide key, else the policy stage's (``flow``, else ``main``:
    the observation-conditioned stage); None if the run did not record it (e.g. runs older than the epoch record)."""
    ts = doc.get("train_summary") or {}
    v = ts.get(name, ts.get(f"flow/{name}", ts.get(f"main/{name}")))
    return None if v is None else float(v)


def _heldout_mse(doc: Mapping[str, Any]) -> float | None:
    """The run's held-out chunk MSE of its last stage (``train_summary``), if it recorded one."""
    return _summary_value(doc, "val_chunk_mse")


def _signed(values: list[float]) -> str:
    mean, std = _mean_std(values)
    return f"{mean:+.1f} ± {std:.1f}" if len(values) > 1 else f"{mean:+.1f}"


def paired_table(docs: list[Mapping[str, Any]], baseline: str) -> str:
    """Markdown table of seed-paired differences against ``baseline``: one row per (method, task).

    Only (task, seed) pairs that both runs finished count, so a partial sweep compares like with like.
    Success Δ is in points per training seed (then mean ± std over seeds); the held-out chunk MSE and
    the median latency and the executed actions' smoothness (lower is smoother) are ratios of the means.
    The last row per method pools every pair, the
    statistic a one-seed-per-task ablation can be read by (a seed's spread is often 10-30 points).
    """
    _check_unique(docs)
    base = {(d["task"], d["seed"]): d for d in docs if d["method"] == baseline}
    if not base:
        raise ValueError(f"no runs of the baseline {baseline!r}; methods present: "
                         f"{', '.join(sorted({d['method'] for d in docs}))}")
    lines = [f"| method | task | seeds | success Δ vs {baseline} (points, per seed) | mean Δ | "
             "held-out chunk MSE ratio | latency ratio | smoothness ratio |", "|---|---|---|---|---:|---:|---:|---:|"]

    def ratio(num: list[float | None], den: list[float | None]) -> str:
        pairs = [(a, b) for a, b in zip(num, den, strict=True) if a is not None and b]
        return f"{np.mean([a for a, _ in pairs]) / np.mean([b for _, b in pairs]):.2f}" if pairs else "—"

    for method in sorted({d["method"] for d in docs} - {baseline}):
        pooled: list[float] = []
        mine = sorted((d for d in docs if d["method"] == method and (d["task"], d["seed"]) in base),
                      key=lambda d: (d["task"], str(d["seed"])))
        for task in dict.fromkeys(d["task"] for d in mine):
            runs = [d for d in mine if d["task"] == task]
            pairs = [(d, base[(task, d["seed"])]) for d in runs]
            deltas = [float(d["aggregated"]["pc_success"]) - float(b["aggregated"]["pc_success"]) for d, b in pairs]
            pooled += deltas
            per_seed = ", ".join(f"{d['seed']}: {x:+.0f}" for (d, _), x in zip(pairs, deltas, strict=True))
            mse = ratio([_heldout_mse(d) for d, _ in pairs], [_heldout_mse(b) for _, b in pairs])
            lat = ratio([d["aggregated"].get("latency_ms_median") for d, _ in pairs],
                        [b["aggregated"].get("latency_ms_median") for _, b in pairs])
            smooth = ratio([d["aggregated"].get("smoothness_mean") for d, _ in pairs],
                           [b["aggregated"].get("smoothness_mean") for _, b in pairs])
            lines.append(f"| {method} | {task} | {len(pairs)} | {per_seed} | "
                         f"{_signed(deltas)} | {mse} | {lat} | {smooth} |")
        if pooled:
            up, down = sum(x > 0 for x in pooled), sum(x < 0 for x in pooled)
            se = float(np.std(pooled, ddof=1) / math.sqrt(len(pooled))) if len(pooled) > 1 else float("nan")
            lines.append(f"| {method} | **all pairs** | {len(pooled)} | {up} up, {down} down, "
                         f"{len(pooled) - up - down} equal | **{np.mean(pooled):+.1f}** (s.e. {se:.1f}) | | | |")
    return "\n".join(lines)

"""Learning-curve figures and a table of a folder of runs (a sweep, or ablation runs).

    python benchmarks/learning_curves.py ROOT [ROOT ...] [--out DIR] [--label dir|method]
    python benchmarks/learning_curves.py default=SWEEP_A/colaflow_nowrist no_norm=SWEEP_B/colaflow_nowrist

Every ``results.json`` under the ROOTs with a ``learning_curve`` is grouped by task; within a task, runs
with the same label (``method``: the method id; ``dir``: the first folder under its ROOT, e.g. an ablation
name; a root written ``NAME=PATH``: NAME for every run under PATH, which is how one method's ablation
sweeps, whose runs all carry the same method id, get a line each) are the training seeds of one curve,
so methods from several sweep folders share one figure. Writes
``curves_<task>.png`` per task and ``curves.md`` (success at every probe point and at the final
50-episode evaluation) into ``--out`` (default: the first ROOT).
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

from colaflow.eval.curve_plots import plot_learning_curves


def named_root(arg: str) -> tuple[str | None, Path]:
    """``"NAME=PATH" -> ("NAME", PATH)``; a plain path has no name of its own (``--label`` decides)."""
    name, sep, path = arg.partition("=")
    if sep and name and "/" not in name:
        return name, Path(path)
    return None, Path(arg)


def collect(roots: list[tuple[str | None, Path]], label: str) -> dict[str, dict[str, list[dict]]]:
    """``{task: {label: [results docs]}}`` of every finished run under the ``roots`` (``named_root`` pairs:
    a name, when given, labels every run under its path; else ``label`` decides)."""
    out: dict[str, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for fixed, root in roots:
        for f in sorted(root.rglob("results.json")):
            doc = json.loads(f.read_text())
            name = fixed or (f.relative_to(root).parts[0] if label == "dir" else doc.get("method", "?"))
            out[doc.get("task", "?")][name].append(doc)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("roots", type=named_root, nargs="+", help="run folders, each PATH or NAME=PATH")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--label", choices=("dir", "method"), default="method")
    args = p.parse_args()
    paths = [path for _, path in args.roots]
    out = args.out or paths[0]
    runs = collect(args.roots, args.label)
    if not runs:
        raise SystemExit(f"no results.json under {', '.join(map(str, paths))}: point at a run or sweep folder")
    lines = ["| task | run | seeds | probe success (step: rate) | final success | train s |", "|---|---|---|---|---|---|"]
    for task, by_label in sorted(runs.items()):
        curves = {k: [d.get("learning_curve") or [] for d in docs] for k, docs in by_label.items()}
        if any(any(c) for c in curves.values()):
            png = plot_learning_curves(curves, out / f"curves_{task.replace('/', '_')}.png", title=task)
            print(f"wrote {png}")
        for name, docs in sorted(by_label.items()):
            probe = "; ".join(
                " ".join(f"{p['step']}:{p['success_rate']:.2f}" for p in (d.get("learning_curve") or []))
                for d in docs)
            final = ", ".join(f"{d['aggregated']['success_rate']:.2f}" for d in docs)
            secs = ", ".join(f"{d.get('train_s', float('nan')):.0f}" for d in docs)
            lines.append(f"| {task} | {name} | {len(docs)} | {probe or '-'} | {final} | {secs} |")
    out.mkdir(parents=True, exist_ok=True)
    (out / "curves.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

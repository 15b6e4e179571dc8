"""Compare evaluations: grouped bars of success, latency and smoothness, and the paper's table.

    python recipes/report.py outputs/*/*/*/results.json --out outputs/report
    python recipes/report.py run_a/results.json run_b/ --baseline dp3

Each argument is a results.json (or a folder holding one) written by recipes/evaluate.py. Runs of
one method and task with different training seeds are averaged (mean ± std). Writes
``report.md`` (the Markdown table, Table II's layout) and ``report.png`` into ``--out``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from colaflow.eval.plots import plot_report
from colaflow.eval.results import group_stats, load_results, paper_table


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("results", nargs="+", help="results.json files (or folders holding one)")
    parser.add_argument("--out", default="outputs/report", help="folder for report.md and report.png")
    parser.add_argument(
        "--baseline", default="dp3", help="method the Δ columns compare against (default dp3)"
    )
    args = parser.parse_args(argv)
    docs = [load_results(p) for p in args.results]
    table = paper_table(docs, baseline=args.baseline)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    png = plot_report(group_stats(docs), out / "report.png")
    sources = "\n".join(f"- `{p}`" for p in args.results)
    (out / "report.md").write_text(
        f"# Evaluation report\n\n{table}\n\n![success, latency and smoothness]({png.name})\n\nResults files:\n{sources}\n"
    )
    print(table)
    print(f"wrote {out / 'report.md'}, {png}")
    return table


if __name__ == "__main__":
    main()

"""The paper's Figure 1 from the results tables.

    python tools/figures.py outputs/multirun/<time>/table1.csv --efficiency outputs/profile/efficiency.csv

The library behind it (what it computes, reads and writes): `eval.analysis.figures`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from eval.analysis.figures import DPI, METRICS, efficiency_ratio, figure_a, figure_b, read_efficiency, read_table


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("table", help="table1.csv written by tools/collect.py")
    parser.add_argument("--efficiency", help="efficiency.csv written by profiling/run.py (for figure 1(b))")
    parser.add_argument("--out", help="output folder (default: the folder of the table)")
    parser.add_argument("--dataset", help="dataset to plot when the table holds several")
    parser.add_argument("--metric", default="SPL", choices=list(METRICS))
    parser.add_argument("--ratio", type=float, default=0.9, help="pruning ratio of figure 1(b), in [0, 1)")
    parser.add_argument("--dpi", type=int, default=DPI)
    args = parser.parse_args(argv)
    if not 0 <= args.ratio < 1:
        parser.error(f"--ratio must be in [0, 1), got {args.ratio}")
    if args.dpi < 10:
        parser.error(f"--dpi must be >= 10, got {args.dpi}")
    out = Path(args.out) if args.out else Path(args.table).parent
    rows = read_table(args.table, args.metric, args.dataset)
    paths = figure_a(rows, out, args.metric, args.dpi)
    if args.efficiency:
        measured = efficiency_ratio(args.efficiency)
        if measured is not None and abs(measured - args.ratio) > 1e-9:
            print(f"warning: {args.efficiency} was measured at ratio {measured:g}, not {args.ratio:g}", file=sys.stderr)
        paths += figure_b(rows, read_efficiency(args.efficiency), out, args.ratio, args.metric, args.dpi)
    print("wrote " + ", ".join(map(str, paths)))


if __name__ == "__main__":
    main()

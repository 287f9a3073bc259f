"""How the embedded agent fails: the episodes of MiniWorld evaluation runs by outcome.

    python tools/failures.py outputs/embedded [--out results/embedded] [--near 2.0] [--workers 2]

The library behind it (what it computes, reads and writes): `eval.analysis.failures`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from eval.analysis.failures import outcome_rows, table, write_outputs
from eval.analysis.tables import find_run_folders


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("paths", nargs="+", help="run folders or folders above them")
    parser.add_argument("--near", type=float, default=2.0, help="m from another object's surface (other_object)")
    parser.add_argument("--out", help="folder for failures.md and failures.csv")
    parser.add_argument("--workers", type=int, default=1, help="processes, one run folder each at a time")
    args = parser.parse_args(argv)
    folders = sorted({f for p in args.paths for f in find_run_folders(Path(p))})
    if not folders:
        raise SystemExit(f"no run folders under {', '.join(args.paths)}")
    if args.workers < 1:
        raise SystemExit(f"--workers must be >= 1, got {args.workers}")
    rows, warnings = outcome_rows(folders, args.near, args.workers)
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(table(rows), end="")
    if args.out:
        write_outputs(rows, args.out)


if __name__ == "__main__":
    main()

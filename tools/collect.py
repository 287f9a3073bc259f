"""Build the paper's Table I from evaluation run folders.

    python tools/collect.py outputs/multirun/2025-01-01_12-00-00 [--out DIR]
    python tools/collect.py outputs/miniworld_goal-val_unseen-miniworld --out results/   # every run below it

The library behind it (what it computes, reads and writes): `eval.analysis.tables`.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from eval.analysis.tables import USABLE, collect, method_order, write_outputs, write_paired


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("paths", nargs="+", help="a multirun folder, or one or more run folders")
    parser.add_argument("--out", help="output folder (default: the input folder, or the common parent of several)")
    parser.add_argument("--stderr", action="store_true", help="show every value ± its standard error over episodes")
    parser.add_argument(
        "--paired", action="append", default=[], metavar="METHOD", help="also write each method minus METHOD"
    )
    args = parser.parse_args(argv)
    collection = collect(args.paths)
    present = sorted({r.method for r in collection.runs if r.status in USABLE}, key=method_order)
    unknown = [m for m in args.paired if m not in present]
    if unknown:
        parser.error(f"--paired {unknown}: no usable runs of it; methods with runs: {', '.join(present)}")
    if args.out:
        out = Path(args.out)
    elif len(args.paths) == 1:
        out = Path(args.paths[0])
    else:
        out = Path(os.path.commonpath([str(Path(p).resolve()) for p in args.paths]))
    for w in collection.warnings:
        print(f"warning: {w}", file=sys.stderr)
    paths = write_outputs(collection, out, args.stderr)
    for reference in args.paired:
        paths.update(write_paired(collection, reference, out))
    print(paths["md"].read_text())
    print("wrote " + ", ".join(str(p) for p in paths.values()))


if __name__ == "__main__":
    main()

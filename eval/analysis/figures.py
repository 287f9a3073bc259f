"""The paper's Figure 1 from the results tables.

The command line is `tools/figures.py`.

(a) SPL (or `--metric`) against the pruning ratio, one line per method, the unpruned model as a
dashed horizontal line; from `table1.csv` (tools/collect.py). (b) FPS (x) against SPL (y) at
`--ratio` (0.9), bubble area proportional to the latency reduction in ms against the unpruned model;
FPS and latency from the efficiency CSV of `profiling/run.py` (which must hold a `none` row and
should be measured at the same ratio), SPL from `table1.csv`. Writes `fig1a_<metric>_vs_ratio` and
`fig1b_fps_vs_<metric>` as PNG and PDF to `--out` (default: the folder of `table1.csv`).
"""

from __future__ import annotations

import csv
import re
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.text import Text
from matplotlib.transforms import Bbox

from eval.analysis.tables import METRICS, REFERENCE, USABLE, display_name, method_order

TABLE_COLUMNS = ("dataset", "method", "ratio", "keep", "metric", "value", "status")
EFFICIENCY_COLUMNS = ("method", "fps", "latency_ms")
FIGSIZE, DPI = (5.0, 3.6), 150
FIGSIZE_A = (6.6, 3.6)  # figure 1(a): the plot plus its legend on the right, outside the data


def _read_csv(path: str | Path, columns: tuple[str, ...], what: str) -> list[dict]:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{what} not found: {path}")
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in columns if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: not a {what} (missing columns {missing}; expected at least {list(columns)})")
        return list(reader)


def read_table(path: str | Path, metric: str = "SPL", dataset: str | None = None) -> list[dict]:
    """Usable rows of one metric and dataset of `table1.csv`, values as floats (`ratio`, `value`,
    `partial`). `dataset` may be left out when the file holds only one."""
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {list(METRICS)}, got {metric!r}")
    rows = _read_csv(path, TABLE_COLUMNS, "table1.csv of tools/collect.py")
    datasets = sorted({r["dataset"] for r in rows})
    if dataset is None:
        if len(datasets) > 1:
            raise ValueError(f"{path} holds several datasets {datasets}: choose one with --dataset")
        dataset = datasets[0] if datasets else None
    elif dataset not in datasets:
        raise ValueError(f"dataset {dataset!r} is not in {path}; valid datasets: {datasets}")
    out = []
    for r in rows:
        if r["dataset"] == dataset and r["metric"] == metric and r["status"] in USABLE and r["value"] != "":
            if r["keep"]:
                print(f"warning: skipping {r['method']} keep={r['keep']} (no ratio axis position)", file=sys.stderr)
                continue
            out.append(
                {
                    "method": r["method"],
                    "ratio": float(r["ratio"]),
                    "value": float(r["value"]),
                    "partial": r["status"] == "partial",
                }
            )
    if not out:
        raise ValueError(f"{path}: no complete or partial {metric} values for dataset {dataset!r}")
    return out


def reference_value(rows: list[dict]) -> float | None:
    """The unpruned model's value (mean over its runs, which should agree; warns when they do not)."""
    values = [r["value"] for r in rows if r["method"] == REFERENCE]
    if not values:
        return None
    if max(values) - min(values) > 1e-9:
        print(f"warning: the unpruned runs differ ({values}); using their mean", file=sys.stderr)
    return sum(values) / len(values)


def method_colors(rows: list[dict]) -> dict[str, tuple]:
    """One colour per pruned method of `rows`, the same in both figures: matplotlib's ten default colours
    in `method_order`, then the light shades of `tab20` (distinct up to 20 methods; they repeat after)."""
    methods = sorted({r["method"] for r in rows if r["method"] != REFERENCE}, key=method_order)
    tab20 = matplotlib.colormaps["tab20"].colors
    palette = [*tab20[0::2], *tab20[1::2]]  # tab20's dark shades are the default colours, in order
    return {m: palette[i % len(palette)] for i, m in enumerate(methods)}


def _save(fig: Figure, out: Path, stem: str) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{stem}.png", out / f"{stem}.pdf"]
    for p in paths:
        fig.savefig(p)
    return paths


def figure_a(rows: list[dict], out: str | Path, metric: str = "SPL", dpi: int = DPI) -> list[Path]:
    """Figure 1(a): `metric` against the pruning ratio per method; unpruned as a dashed line."""
    fig = Figure(figsize=FIGSIZE_A, dpi=dpi, layout="constrained")
    ax = fig.subplots()
    colors = method_colors(rows)
    ratios = sorted({r["ratio"] for r in rows if r["method"] != REFERENCE})
    for m in colors:
        pts = sorted((r["ratio"], r["value"], r["partial"]) for r in rows if r["method"] == m)
        label = display_name(m) + (" (partial)" if any(p[2] for p in pts) else "")
        ax.plot([100 * p[0] for p in pts], [p[1] for p in pts], marker="o", label=label, color=colors[m])
    ref = reference_value(rows)
    if ref is not None:
        ax.axhline(ref, color="grey", linestyle="--", label=display_name(REFERENCE))
    ax.set_xticks([100 * r for r in ratios], [f"{100 * r:g}%" for r in ratios])
    ax.set_xlabel("Pruning ratio")
    ax.set_ylabel(f"{metric} (m)" if metric == "NE" else f"{metric} (%)")
    ax.grid(alpha=0.3)
    fig.legend(loc="outside right upper", fontsize="small")
    return _save(fig, Path(out), f"fig1a_{metric.lower()}_vs_ratio")


def read_efficiency(path: str | Path) -> dict[str, dict]:
    """`method -> {fps, latency_ms}` from profiling/run.py's efficiency CSV."""
    rows = _read_csv(path, EFFICIENCY_COLUMNS, "efficiency CSV of profiling/run.py")
    out = {}
    for r in rows:
        try:
            out[r["method"]] = {"fps": float(r["fps"]), "latency_ms": float(r["latency_ms"])}
        except ValueError as err:
            raise ValueError(f"{path}: method {r['method']!r} has no numeric fps / latency_ms ({err})") from err
    if REFERENCE not in out:
        raise ValueError(
            f"{path}: no {REFERENCE!r} row; the bubble size is the latency reduction against the unpruned model "
            f"(profile with pruners=[none,...])"
        )
    return out


def efficiency_ratio(path: str | Path) -> float | None:
    """The ratio in the header of the `efficiency.md` written next to the CSV, if there is one."""
    md = Path(path).with_name("efficiency.md")
    match = re.search(r"\bratio=([0-9.]+)", md.read_text()) if md.exists() else None
    return float(match[1]) if match else None


def figure_b(
    rows: list[dict], efficiency: dict[str, dict], out: str | Path, ratio: float = 0.9, metric: str = "SPL", dpi=DPI
) -> list[Path]:
    """Figure 1(b): FPS against `metric` at `ratio`; bubble area ~ latency reduction (ms) vs unpruned."""
    if not 0 <= ratio < 1:
        raise ValueError(f"ratio must be in [0, 1), got {ratio!r}")
    value = {r["method"]: r["value"] for r in rows if abs(r["ratio"] - ratio) < 1e-9 and r["method"] != REFERENCE}
    methods = sorted((m for m in efficiency if m != REFERENCE and m in value), key=method_order)
    skipped = sorted(set(efficiency) - set(methods) - {REFERENCE})
    if skipped:
        print(f"warning: no {metric} at ratio {ratio:g} for {skipped}; left out of figure 1(b)", file=sys.stderr)
    if not methods:
        raise ValueError(f"no method has both an efficiency row and a {metric} value at ratio {ratio:g}")
    base = efficiency[REFERENCE]["latency_ms"]
    reduction = {m: base - efficiency[m]["latency_ms"] for m in methods}
    largest = max([v for v in reduction.values() if v > 0], default=1.0)
    fig = Figure(figsize=FIGSIZE, dpi=dpi, layout="constrained")
    ax = fig.subplots()
    bubbles, colors = [], method_colors(rows)
    for m in methods:
        x, y, red = efficiency[m]["fps"], value[m], reduction[m]
        size = 80 + 1200 * max(red, 0.0) / largest
        ax.scatter([x], [y], s=size, alpha=0.5, color=colors[m], edgecolors="black", linewidths=0.5)
        bubbles.append((x, y, size**0.5 / 2, f"{display_name(m)} {-red:+.1f} ms"))
    ref = reference_value(rows)
    if ref is not None:
        ax.scatter([efficiency[REFERENCE]["fps"]], [ref], marker="x", color="grey", label=display_name(REFERENCE))
        ax.legend(fontsize="small")
    ax.margins(0.25)
    ax.set_xlabel("FPS")
    ax.set_ylabel(f"{metric} (m)" if metric == "NE" else f"{metric} (%)")
    ax.set_title(f"ratio {ratio:g}; bubble: latency reduction vs unpruned ({base:.1f} ms)", fontsize="small")
    ax.grid(alpha=0.3)
    label_bubbles(fig, ax, bubbles)
    return _save(fig, Path(out), f"fig1b_fps_vs_{metric.lower()}")


SIDES = ((0, 1, "center", "bottom"), (0, -1, "center", "top"), (1, 0, "left", "center"), (-1, 0, "right", "center"))
CORNERS = ((1, 1, "left", "bottom"), (-1, 1, "right", "bottom"), (1, -1, "left", "top"), (-1, -1, "right", "top"))
RINGS = 4  # label distances tried: next to the bubble, then 1..3 steps of RING_STEP points further out
RING_STEP = 14.0


def label_bubbles(fig: Figure, ax, bubbles: list[tuple[float, float, float, str]]) -> list[Bbox]:
    """Write each bubble's label `(x, y, radius in points, text)` just above, below, right or left of it: the
    first side whose label overlaps no bubble and no earlier label and stays inside the axes; when none is
    free, the same sides and the corners further out, with a line to the bubble (above when nothing is free).
    Returns the labels' display boxes, in order."""
    FigureCanvasAgg(fig).draw()  # settles the layout, so that data -> display positions hold
    renderer = fig.canvas.get_renderer()
    scale = fig.dpi / 72  # points -> pixels
    inside = ax.get_window_extent(renderer)
    taken = []
    for x, y, radius, _ in bubbles:
        cx, cy = ax.transData.transform((x, y))
        taken.append(
            Bbox.from_extents(cx - radius * scale, cy - radius * scale, cx + radius * scale, cy + radius * scale)
        )
    places = [(0, side) for side in SIDES] + [(ring, side) for ring in range(1, RINGS) for side in SIDES + CORNERS]

    def place(x: float, y: float, radius: float, text: str, ring: int, side: tuple) -> tuple:
        dx, dy, ha, va = side
        gap = radius + 2 + ring * RING_STEP
        line = {"arrowprops": {"arrowstyle": "-", "color": "grey", "lw": 0.5}} if ring else {}
        note = ax.annotate(
            text,
            (x, y),
            xytext=(dx * gap, dy * gap),
            textcoords="offset points",
            ha=ha,
            va=va,
            fontsize="x-small",
            **line,
        )
        note.update_positions(renderer)
        return note, Text.get_window_extent(note, renderer)  # the text alone, not its line

    for bubble in bubbles:
        for ring, side in places:
            note, box = place(*bubble, ring, side)
            fits = inside.x0 <= box.x0 and box.x1 <= inside.x1 and inside.y0 <= box.y0 and box.y1 <= inside.y1
            if fits and not any(box.overlaps(t) for t in taken):
                break
            note.remove()
        else:
            note, box = place(*bubble, *places[0])  # nothing is free: above
        taken.append(box)
    return taken[len(bubbles) :]  # the labels' boxes, after the bubbles'

"""tools/figures.py and tools/visualize_tokens.py: figure sizes from tiny inputs, the kept-mask helper's values."""

import csv

import numpy as np
import pytest
import torch
from PIL import Image
from scripts import run_script

from eval.analysis import figures
from eval.analysis import tokens as vt
from pruners import Selection

EFFICIENCY = [
    "method,fps,tflops,latency_ms,p90_ms,pruner_ms,prompt_tokens,latency_vs_none,tflops_vs_none",
    "none,4.0,1.5,250.0,260.0,,900,1.0,1.0",
    "ours,5.0,0.5,200.0,210.0,3.0,200,0.8,0.33",
    "divprune,4.5,0.4,225.0,230.0,2.0,200,0.9,0.27",
    "sparsevlm,4.2,,240.0,245.0,,900,0.96,",
]


def write_table(path, spl):
    """A table1.csv with SPL values `{(method, ratio): value}` (plus an SR row each, to be ignored)."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["dataset", "method", "ratio", "keep", "metric", "value", "status"])
        w.writeheader()
        for (m, r), v in spl.items():
            for metric in ("SPL", "SR"):
                w.writerow(dict(dataset="r2r", method=m, ratio=r, keep="", metric=metric, value=v, status="complete"))
    return path


SPL = {("none", 0.9): 50.0, ("ours", 0.7): 48.0, ("ours", 0.8): 45.0, ("ours", 0.9): 40.0}
SPL |= {("divprune", 0.7): 40.0, ("divprune", 0.9): 20.0}


def inches(size, dpi):
    """A figure's pixel size: its declared size in inches at `dpi` (the constrained layout never crops)."""
    return round(size[0] * dpi), round(size[1] * dpi)


def png_size(path):
    with Image.open(path) as img:
        return img.size


@pytest.mark.slow
def test_figure_a_and_b_sizes(tmp_path):
    table = write_table(tmp_path / "table1.csv", SPL)
    (tmp_path / "efficiency.csv").write_text("\n".join(EFFICIENCY) + "\n")
    rows = figures.read_table(table)
    assert sorted((r["method"], r["ratio"], r["value"]) for r in rows)[0] == ("divprune", 0.7, 40.0)
    assert len(rows) == len(SPL) and figures.reference_value(rows) == 50.0
    a = figures.figure_a(rows, tmp_path / "out", dpi=40)
    assert [p.name for p in a] == ["fig1a_spl_vs_ratio.png", "fig1a_spl_vs_ratio.pdf"]
    assert png_size(a[0]) == inches(figures.FIGSIZE_A, 40) == (264, 144) and a[1].stat().st_size > 0
    eff = figures.read_efficiency(tmp_path / "efficiency.csv")
    assert eff["ours"] == {"fps": 5.0, "latency_ms": 200.0}
    b = figures.figure_b(rows, eff, tmp_path / "out", ratio=0.9, dpi=40)
    assert png_size(b[0]) == inches(figures.FIGSIZE, 40) and b[1].name == "fig1b_fps_vs_spl.pdf"
    run_script("figures", [str(table), "--efficiency", str(tmp_path / "efficiency.csv"), "--dpi", "30"])
    assert png_size(tmp_path / "fig1a_spl_vs_ratio.png") == inches(figures.FIGSIZE_A, 30)
    assert png_size(tmp_path / "fig1b_fps_vs_spl.png") == inches(figures.FIGSIZE, 30)


def test_bubble_labels_go_where_they_overlap_no_bubble_and_no_other_label():
    fig = figures.Figure(figsize=figures.FIGSIZE, dpi=40, layout="constrained")
    ax = fig.subplots()
    ax.set_xlim(0, 10)
    ax.set_ylim(0, 10)
    bubbles = [(5.0, 5.0, 10.0, "first"), (5.0, 5.0, 10.0, "second"), (5.2, 5.0, 10.0, "third"), (1.0, 1.0, 5.0, "x")]
    boxes = figures.label_bubbles(fig, ax, bubbles)
    centre = ax.transData.transform((5.0, 5.0))
    assert boxes[0].y0 > centre[1] and boxes[1].y1 < centre[1]  # above, then below: the same spot
    assert boxes[2].x0 > centre[0]  # above and below are taken: to the right
    assert not any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1 :])
    assert boxes[3].y0 > ax.transData.transform((1.0, 1.0))[1]  # a free bubble: above


def test_crowded_bubble_labels_move_further_out_and_stay_apart_and_inside_the_axes():
    fig = figures.Figure(figsize=figures.FIGSIZE, dpi=72, layout="constrained")
    ax = fig.subplots()
    ax.set_xlim(0, 10)
    ax.set_ylim(0, 10)
    bubbles = [(5.0 + 0.1 * i, 5.0, 12.0, f"method {i} -1.0 ms") for i in range(7)]
    boxes = figures.label_bubbles(fig, ax, bubbles)
    assert not any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1 :])
    inside = ax.get_window_extent()
    assert all(inside.x0 <= b.x0 and b.x1 <= inside.x1 and inside.y0 <= b.y0 and b.y1 <= inside.y1 for b in boxes)
    lines = [n for n in ax.texts if getattr(n, "arrow_patch", None) is not None]
    assert len(ax.texts) == 7 and 3 <= len(lines) < 7  # the first four sides are free, the rest further out


def test_figure_input_errors(tmp_path):
    table = write_table(tmp_path / "table1.csv", SPL)
    rows = figures.read_table(table)
    with pytest.raises(ValueError, match="metric must be one of .*got 'spl'"):
        figures.read_table(table, metric="spl")
    with pytest.raises(ValueError, match="dataset 'rxr' is not in .*valid datasets: \\['r2r'\\]"):
        figures.read_table(table, dataset="rxr")
    with pytest.raises(FileNotFoundError, match="efficiency CSV of profiling/run.py not found: .*nope.csv"):
        figures.read_efficiency(tmp_path / "nope.csv")
    (tmp_path / "eff.csv").write_text("\n".join(EFFICIENCY[:1] + EFFICIENCY[2:]) + "\n")
    with pytest.raises(ValueError, match="no 'none' row"):
        figures.read_efficiency(tmp_path / "eff.csv")
    (tmp_path / "bad.csv").write_text("method,speed\nours,1\n")
    with pytest.raises(ValueError, match="missing columns \\['fps', 'latency_ms'\\]"):
        figures.read_efficiency(tmp_path / "bad.csv")
    eff = {"none": {"fps": 1.0, "latency_ms": 10.0}, "ours": {"fps": 2.0, "latency_ms": 5.0}}
    with pytest.raises(ValueError, match="ratio must be in \\[0, 1\\), got 1.5"):
        figures.figure_b(rows, eff, tmp_path, ratio=1.5)
    with pytest.raises(ValueError, match="no method has both .* at ratio 0.5"):
        figures.figure_b(rows, eff, tmp_path, ratio=0.5)


def test_selection_masks_values():
    sel = Selection(torch.tensor([[0, 2], [1, 4]]), torch.tensor([[0, 1, 2, 3], [0, 5, 7, 11]]))
    masks = vt.selection_masks(sel, num_history=2, num_tokens=6, index=1)
    assert masks.tolist() == [
        [True, False, False, False, False, True],  # memory frame 0: tokens 0, 5
        [False, True, False, False, False, True],  # memory frame 1: flat 7, 11 -> tokens 1, 5
        [False, True, False, False, True, False],  # current: 1, 4
    ]
    assert vt.selection_masks(Selection(torch.tensor([[3]])), 0, 4).tolist() == [[False, False, False, True]]
    with pytest.raises(ValueError, match="history indices must lie in \\[0, 12\\), got \\[0, 12\\]"):
        vt.selection_masks(Selection(torch.tensor([[0]]), torch.tensor([[0, 12]])), 2, 6)
    with pytest.raises(ValueError, match="current indices must lie in \\[0, 6\\)"):
        vt.selection_masks(Selection(torch.tensor([[6]])), 0, 6)
    with pytest.raises(ValueError, match="num_history is 2 but the selection has no history"):
        vt.selection_masks(Selection(torch.tensor([[0]])), 2, 6)


def test_overlay_darkens_pruned_and_outlines_kept_regions():
    frame = np.full((13, 13, 3), 100, dtype=np.uint8)  # cropped to the 12 x 12 grid area
    mask = np.zeros(9, dtype=bool)
    mask[[3, 4]] = True  # row 1, columns 0 and 1: one kept region of two patches
    img = vt.overlay(frame, mask, grid=3, patch=4, dim=0.3)
    assert img.shape == (12, 12, 3)
    assert (img[0:4] == 30).all() and (img[8:12] == 30).all() and (img[4:8, 8:12] == 30).all()
    outline = np.array(vt.OUTLINE, dtype=np.uint8)
    assert (img[4, 0:8] == outline).all() and (img[7, 0:8] == outline).all()  # top and bottom sides
    assert (img[4:8, 0] == outline).all() and (img[4:8, 7] == outline).all()  # outer left and right
    assert (img[5:7, 1:7] == 100).all()  # inside, and no line between the two kept patches
    with pytest.raises(ValueError, match="mask must have shape \\(9,\\)"):
        vt.overlay(frame, mask[:4], grid=3, patch=4)


@pytest.fixture(scope="module")
def model():
    from models.streamvln import StreamVLN

    return StreamVLN.from_preset("tiny", seed=0)


def test_token_figure_from_synthetic_frames(model, tmp_path):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (48, 48, 3), dtype=np.uint8) for _ in range(4)]
    history, masks = vt.kept_masks(model, frames, ["none", "ours", "random"], ratio=0.9)
    assert history == [0, 1, 2] and list(masks) == ["none", "ours", "random"]
    assert masks["none"].shape == (4, 729) and masks["none"].all()
    for name in ("ours", "random"):
        assert masks[name].shape == (4, 729)
        assert masks[name][-1].sum() == 72 and masks[name][:-1].sum() == 3 * 72  # pooled history budget
    assert model.last_call is None  # the selection ran without an LLM call
    out = vt.draw(model, history, masks, tmp_path / "tokens.png", title="Walk to the red box.", dpi=20)
    assert png_size(out) == inches((4 * vt.CELL_INCHES, 3 * vt.CELL_INCHES + 0.5), 20)  # 4 frames x 3 pruners, a title
    with pytest.raises(ValueError, match="'sparsevlm' prunes inside the LLM.*vision-side pruners: cdpruner, divprune"):
        vt.make_pruner("sparsevlm", 0.9)
    with pytest.raises(
        FileNotFoundError, match="no pruner config .*conf/pruner/nope.yaml; valid pruners: cdpruner, dart, divprune"
    ):
        vt.make_pruner("nope", 0.9)


def test_frame_folder(tmp_path):
    for i in range(2):
        Image.fromarray(np.full((8, 8, 3), i * 50, dtype=np.uint8)).save(tmp_path / f"f{i}.png")
    (tmp_path / "notes.txt").write_text("not a frame")
    frames = vt.folder_frames(tmp_path)
    assert len(frames) == 2 and frames[1].shape == (8, 8, 3) and frames[1][0, 0, 0] == 50
    with pytest.raises(FileNotFoundError, match="no images .* in .*empty"):
        (tmp_path / "empty").mkdir()
        vt.folder_frames(tmp_path / "empty")


def test_every_method_has_its_own_colour_and_keeps_it_in_both_figures(monkeypatch, tmp_path):
    names = [f"m{i:02d}" for i in range(12)]  # more methods than matplotlib's ten default colours
    rows = [
        {"method": m, "ratio": r, "value": 10.0 + i, "partial": False} for i, m in enumerate(names) for r in (0.7, 0.9)
    ]
    rows.append({"method": "none", "ratio": 0.0, "value": 50.0, "partial": False})
    colors = figures.method_colors(rows)
    assert list(colors) == names and len(set(colors.values())) == 12
    figs = []
    monkeypatch.setattr(figures, "_save", lambda fig, out, stem: figs.append(fig) or [])
    figures.figure_a(rows, tmp_path, dpi=20)
    eff = {m: {"fps": 1.0 + i, "latency_ms": 100.0 - i} for i, m in enumerate(["none", *names[::-1]])}
    figures.figure_b(rows, eff, tmp_path, dpi=20)
    (ax_a,), (ax_b,) = figs[0].axes, figs[1].axes
    line = {ln.get_label(): ln.get_color() for ln in ax_a.get_lines()}
    bubble = [tuple(c.get_facecolor()[0][:3]) for c in ax_b.collections[: len(names)]]
    assert [line[m] for m in names] == [colors[m] for m in names]
    assert bubble == [tuple(colors[m][:3]) for m in names]

"""Which visual tokens each pruner keeps, drawn over the frames (the paper's qualitative figure).

The command line is `tools/visualize_tokens.py`.

Frames come from the embedded MiniWorld benchmark (the expert's first `--steps` frames of a
val_unseen episode) or from a folder of images (sorted by name). The last frame is the current one;
the memory frames are those StreamVLN shows at that step on a window's first call
(`models.streamvln.history_indices`). For each pruner the StreamVLN backend (tiny preset or a
checkpoint) encodes the frames and selects exactly as in an evaluation step (`visual_tokens`).
One PNG: rows = pruners, columns = memory frames then the current frame, as the vision tower sees
them (resized, cropped to the patch grid), pruned patches darkened, kept patches outlined.
In-LLM pruners (SparseVLM, FastV) choose tokens inside the LLM and are not drawn.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import matplotlib
import numpy as np
import torch

matplotlib.use("Agg")
from matplotlib.figure import Figure

from eval.loop import pruner_settings
from models.streamvln import StreamVLN, history_indices
from pruners import LLMPruner, Selection, build_pruner, list_pruners

DEFAULT_PRUNERS = ("ours", "divprune", "vispruner", "random")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
OUTLINE = (255, 215, 0)
CELL_INCHES, DPI = 2.0, 150


def selection_masks(selection: Selection, num_history: int, num_tokens: int, index: int = 0) -> np.ndarray:
    """Kept-token masks `(num_history + 1, num_tokens)` of batch item `index`: one row per memory
    frame (from the flat `frame * N + token` history indices), then the current frame."""
    masks = np.zeros((num_history + 1, num_tokens), dtype=bool)
    cur = selection.current[index].cpu().numpy()
    if cur.size and (cur.min() < 0 or cur.max() >= num_tokens):
        raise ValueError(f"current indices must lie in [0, {num_tokens}), got [{cur.min()}, {cur.max()}]")
    masks[-1, cur] = True
    if num_history:
        if selection.history is None:
            raise ValueError(f"num_history is {num_history} but the selection has no history indices")
        hist = selection.history[index].cpu().numpy()
        if hist.size and (hist.min() < 0 or hist.max() >= num_history * num_tokens):
            raise ValueError(
                f"history indices must lie in [0, {num_history * num_tokens}), got [{hist.min()}, {hist.max()}]"
            )
        masks[hist // num_tokens, hist % num_tokens] = True
    return masks


def overlay(frame: np.ndarray, mask: np.ndarray, grid: int, patch: int, dim: float = 0.3, width: int = 0) -> np.ndarray:
    """The frame cropped to the `grid x grid` patches of `patch` pixels, pruned patches scaled by
    `dim`, the outline of the kept regions (patch sides that face a pruned patch or the border)
    drawn in `OUTLINE`, `width` px wide (0: `max(1, patch // 7)`). `mask`: `(grid * grid,)`, row-major."""
    side = grid * patch
    if frame.shape[0] < side or frame.shape[1] < side:
        raise ValueError(f"frame {frame.shape[:2]} is smaller than the {grid}x{grid} grid of {patch}-px patches")
    if mask.shape != (grid * grid,):
        raise ValueError(f"mask must have shape ({grid * grid},), got {mask.shape}")
    width = width or max(1, patch // 7)
    kept = mask.reshape(grid, grid)
    img = frame[:side, :side].astype(np.float32)
    img[~np.kron(kept, np.ones((patch, patch), dtype=bool))] *= dim
    img = np.rint(img).astype(np.uint8)
    padded = np.pad(kept, 1)
    line = np.zeros((side, side), dtype=bool)
    for shift, rows, cols in (
        ((0, 1), slice(0, width), slice(None)),  # top: the patch above is pruned
        ((2, 1), slice(patch - width, patch), slice(None)),  # bottom
        ((1, 0), slice(None), slice(0, width)),  # left
        ((1, 2), slice(None), slice(patch - width, patch)),  # right
    ):
        facing = kept & ~padded[shift[0] : shift[0] + grid, shift[1] : shift[1] + grid]
        edge = np.zeros((patch, patch), dtype=bool)
        edge[rows, cols] = True
        line |= np.kron(facing, edge)
    img[line] = OUTLINE
    return img


def make_pruner(name: str, ratio: float, seed: int = 0):
    """A pruner with its `conf/pruner/<name>.yaml` settings (`eval.loop.pruner_settings`)."""
    pruner = build_pruner(name, ratio=ratio, seed=seed, **pruner_settings(name))
    if isinstance(pruner, LLMPruner):
        drawable = [p for p in list_pruners() if not isinstance(build_pruner(p), LLMPruner)]
        raise ValueError(
            f"pruner {name!r} prunes inside the LLM, so it has no per-frame selection to draw; "
            f"vision-side pruners: {', '.join(drawable)}"
        )
    pruner.decode_layer = None  # only the selection before the LM is drawn or measured (DyCoke: its stage 1)
    pruner.llm_layers = ()  # (PruneVid, HoliTom, MustDrop: their pre-LLM stage)
    return pruner


def kept_masks(model: StreamVLN, frames: list[np.ndarray], pruners: list[str], ratio: float, seed: int = 0):
    """Memory frame indices and, per pruner, the kept-token masks `(T + 1, N)` of the decision at
    the last frame, selected by the backend itself."""
    model.reset("")
    for f in frames:
        model.frames.add(f)
    current = len(frames) - 1
    history = history_indices(current, model.num_history)
    n = model.grid**2
    out = {}
    for name in pruners:
        model.set_pruner(make_pruner(name, ratio, seed))
        with torch.no_grad():
            _, _, info = model.visual_tokens(current, history)
        if "kept_current" in info:  # the pruner removed tokens
            hist = info["kept_history"]
            sel = Selection(torch.tensor([info["kept_current"]]), None if hist is None else torch.tensor([hist]))
        else:
            sel = Selection(torch.arange(n)[None], torch.arange(len(history) * n)[None] if history else None)
        out[name] = selection_masks(sel, len(history), n)
    return history, out


def draw(model: StreamVLN, history: list[int], masks: dict, out: str | Path, title: str = "", dpi: int = DPI) -> Path:
    """One PNG: a row per pruner, a column per memory frame plus the current frame."""
    frames = [model.frames.frame(i) for i in [*history, len(model.frames) - 1]]
    grid = model.grid
    patch = model.frames.image_size // grid
    rows, cols = len(masks), len(frames)
    head = 0.5 if title else 0.0
    fig = Figure(figsize=(cols * CELL_INCHES, rows * CELL_INCHES + head), dpi=dpi, layout="constrained")
    if title:
        fig.suptitle(textwrap.fill(title, width=int(cols * CELL_INCHES * 12)), fontsize="small")
    axes = np.asarray(fig.subplots(rows, cols, squeeze=False))
    n = grid * grid
    for r, (name, m) in enumerate(masks.items()):
        for c, frame in enumerate(frames):
            ax = axes[r, c]
            ax.imshow(overlay(frame, m[c], grid, patch))
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_xlabel(f"{int(m[c].sum())}/{n}", fontsize="x-small", labelpad=1)
            if r == 0:
                label = f"current (t={len(model.frames) - 1})" if c == cols - 1 else f"memory t={history[c]}"
                ax.set_title(label, fontsize="x-small")
        axes[r, 0].set_ylabel(name, fontsize="small")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    return out


def miniworld_frames(episode: int = 0, steps: int = 33, split: str = "val_unseen") -> tuple[str, list[np.ndarray]]:
    """Instruction and the expert's first `steps` frames of MiniWorld episode `episode` (the last
    frame repeats once the expert has stopped)."""
    from eval.envs.miniworld import MiniWorldVLN, load_miniworld

    episodes = load_miniworld(split, episode + 1)
    if not 0 <= episode < len(episodes):
        raise ValueError(f"episode must be in [0, {len(episodes)}), got {episode}")
    ep = episodes[episode]
    env = MiniWorldVLN(image_size=224)
    frames = [env.reset(ep)]
    while len(frames) < steps:
        frames.append(env.step(env.expert_action()) if not env.done else frames[-1])
    return ep.instruction, frames


def folder_frames(folder: str | Path) -> list[np.ndarray]:
    """The images of `folder` (sorted by name) as RGB uint8 arrays."""
    from PIL import Image

    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"frame folder not found: {folder}")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
    return [np.asarray(Image.open(p).convert("RGB")) for p in paths]

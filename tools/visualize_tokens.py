"""Which visual tokens each pruner keeps, drawn over the frames (the paper's qualitative figure).

    python tools/visualize_tokens.py --out tokens.png                       # MiniWorld episode 0
    python tools/visualize_tokens.py --frames my_frames/ --instruction "Go to the red box." --ratio 0.8
    python tools/visualize_tokens.py --checkpoint /ckpt/StreamVLN_... --pruners ours,divprune,vispruner

The library behind it (what it computes, reads and writes): `eval.analysis.tokens`.
"""

from __future__ import annotations

import argparse

from eval.analysis.tokens import DEFAULT_PRUNERS, DPI, draw, folder_frames, kept_masks, miniworld_frames
from models.streamvln import StreamVLN


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="outputs/tokens.png", help="output PNG")
    parser.add_argument("--frames", help="folder of images (default: a MiniWorld expert rollout)")
    parser.add_argument("--episode", type=int, default=0, help="MiniWorld val_unseen episode index")
    parser.add_argument("--steps", type=int, default=33, help="MiniWorld frames; the last is the current one")
    parser.add_argument("--instruction", help="title (default: the MiniWorld episode's instruction)")
    parser.add_argument("--pruners", default=",".join(DEFAULT_PRUNERS), help="comma-separated pruner names")
    parser.add_argument("--ratio", type=float, default=0.9, help="fraction of tokens removed, in [0, 1)")
    parser.add_argument("--preset", default="tiny", help="StreamVLN preset (random weights) when no checkpoint")
    parser.add_argument("--checkpoint", help="StreamVLN checkpoint folder (StreamVLN.from_pretrained)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dpi", type=int, default=DPI)
    args = parser.parse_args(argv)
    if not 0 <= args.ratio < 1:
        parser.error(f"--ratio must be in [0, 1), got {args.ratio}")
    if args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")
    if args.dpi < 10:
        parser.error(f"--dpi must be >= 10, got {args.dpi}")
    pruners = [p.strip() for p in args.pruners.split(",") if p.strip()]
    if not pruners:
        parser.error("--pruners must name at least one pruner")
    if args.frames:
        title, frames = args.instruction or "", folder_frames(args.frames)
    else:
        instruction, frames = miniworld_frames(args.episode, args.steps)
        title = args.instruction or instruction
    if args.checkpoint:
        model = StreamVLN.from_pretrained(args.checkpoint, dtype="float32")
    else:
        model = StreamVLN.from_preset(args.preset, seed=args.seed)
    history, masks = kept_masks(model, frames, pruners, args.ratio, args.seed)
    title = f"{title}  [ratio {args.ratio:g}]".strip()
    print(f"wrote {draw(model, history, masks, args.out, title, args.dpi)}")


if __name__ == "__main__":
    main()

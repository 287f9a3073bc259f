"""Write a random StreamVLN or NaVILA checkpoint folder in the released layout (for loading tests
and demos).

    python tools/make_tiny_checkpoint.py out/streamvln_tiny --model streamvln --preset tiny --seed 0
    python tools/make_tiny_checkpoint.py out/navila_tiny --model navila

StreamVLN: one folder with config.json (the release's field names), sharded safetensors with its
key names (`model.vision_tower.vision_tower.vision_model.*`, `model.mm_projector.{0,2}.*`,
`model.layers.*`, `lm_head.*`) and tokenizer files. NaVILA: config.json plus `llm/` (Llama
weights and tokenizer), `vision_tower/` and `mm_projector/` (`layers.1/2/4.*`) subfolders.
"""

from __future__ import annotations

import argparse

from models import backend_class, list_backends


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder")
    ap.add_argument("--model", choices=list_backends(), default="streamvln")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-shard-mb", type=float, default=1024)
    args = ap.parse_args()
    model = backend_class(args.model).from_preset(args.preset, seed=args.seed)
    model.save_pretrained(args.folder, max_shard_bytes=int(args.max_shard_mb * 2**20))
    print(f"wrote {args.folder}")


if __name__ == "__main__":
    main()

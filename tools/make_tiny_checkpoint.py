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
import json
from pathlib import Path

from models.checkpoints import write_safetensors
from models.navila import NaVILA
from models.streamvln import QWEN_FIELDS, StreamVLN
from models.tokenizer import build_tiny_tokenizer


def write_streamvln(folder: str | Path, preset: str = "tiny", seed: int = 0, max_shard_bytes: int = 2**30) -> StreamVLN:
    """Write the checkpoint of `StreamVLN.from_preset(preset, seed)` to `folder`; returns the model."""
    model = StreamVLN.from_preset(preset, seed=seed)
    save_streamvln(model, folder, f"stprune/siglip-{preset}", max_shard_bytes)
    return model


def save_streamvln(model: StreamVLN, folder: str | Path, tower: str, max_shard_bytes: int = 2**30) -> None:
    """Write `model` (its weights, config and the offline tokenizer) in the released StreamVLN layout;
    `window` (steps per window, 32 when absent, as released), `keep_positions` (false when absent)
    `vision_window` (null when absent: global attention) and `stop_bias` (the decoding's STOP logit bias,
    0 when absent) are this project's fields."""
    folder = Path(folder)
    llm, vision = model.llm.config, model.vision.config
    config = {
        "architectures": ["LlavaQwenForCausalLM"],
        "model_type": "llava_qwen",
        **{k: getattr(llm, k) for k in QWEN_FIELDS},
        "hidden_act": "silu",
        "torch_dtype": "float32",
        "mm_vision_tower": tower,
        "vision_config": {"num_attention_heads": vision.num_attention_heads, "image_size": vision.image_size},
        "mm_hidden_size": vision.hidden_size,
        "mm_projector_type": "mlp2x_gelu",
        "mm_spatial_pool_mode": model.spatial_pool,
        "mm_spatial_pool_stride": None,
        "mm_vision_select_layer": -2,
        "mm_vision_select_feature": "patch",
        "mm_patch_merge_type": "flat",
        "mm_tunable_parts": "mm_vision_tower,mm_mlp_adapter,mm_language_model",
        "image_aspect_ratio": "anyres_max_9",
        "num_history": model.num_history,
        "num_future_steps": 4,
        "window": model.window_size,
        "keep_positions": model.keep_positions,
        "vision_window": model.vision.window,
        "stop_bias": model.stop_bias,
        "tokenizer_model_max_length": 32768,
        "tokenizer_padding_side": "right",
        "use_mm_proj": True,
    }
    write_safetensors(model.checkpoint_state(), folder, max_shard_bytes)
    (folder / "config.json").write_text(json.dumps(config, indent=2))
    build_tiny_tokenizer().save_pretrained(folder)


def write_navila(folder: str | Path, preset: str = "tiny", seed: int = 0, max_shard_bytes: int = 2**30) -> NaVILA:
    """Write the checkpoint of `NaVILA.from_preset(preset, seed)` to `folder`; returns the model."""
    folder = Path(folder)
    model = NaVILA.from_preset(preset, seed=seed)
    subs = {"llm": model.llm, "vision_tower": model.vision.vision_tower, "mm_projector": model.mm_projector}
    for name, module in subs.items():
        write_safetensors({k: v.detach() for k, v in module.state_dict().items()}, folder / name, max_shard_bytes)
    model.llm.config.save_pretrained(folder / "llm")
    model.vision.config.save_pretrained(folder / "vision_tower")
    (folder / "mm_projector" / "config.json").write_text(
        json.dumps(
            {
                "architectures": ["MultimodalProjector"],
                "mm_projector_type": "mlp_downsample",
                "model_type": "v2l_projector",
            }
        )
    )
    model.tokenizer.save_pretrained(folder / "llm")
    config = {
        "architectures": ["LlavaLlamaModel"],
        "model_type": "llava_llama",
        "llm_cfg": {"architectures": ["LlamaForCausalLM"], "model_type": "llama"},
        "vision_tower_cfg": {"architectures": ["SiglipVisionModel"], "model_type": "siglip_vision_model"},
        "mm_projector_cfg": {"architectures": ["MultimodalProjector"], "mm_projector_type": "mlp_downsample"},
        "hidden_size": model.llm.config.hidden_size,
        "mm_hidden_size": model.vision.config.hidden_size,
        "image_aspect_ratio": "resize",
        "num_video_frames": model.num_frames,
        "mm_vision_select_layer": -2,
        "mm_vision_select_feature": "cls_patch",
        "mm_use_im_start_end": False,
        "mm_use_im_patch_token": False,
        "model_dtype": "torch.float32",
    }
    (folder / "config.json").write_text(json.dumps(config, indent=2))
    return model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder")
    ap.add_argument("--model", choices=["streamvln", "navila"], default="streamvln")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-shard-mb", type=float, default=1024)
    args = ap.parse_args()
    write = write_streamvln if args.model == "streamvln" else write_navila
    write(args.folder, args.preset, args.seed, int(args.max_shard_mb * 2**20))
    print(f"wrote {args.folder}")


if __name__ == "__main__":
    main()

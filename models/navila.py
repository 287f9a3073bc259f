"""NaVILA-like agent on transformers: SigLIP (`hidden_states[-2]`, or the checkpoint's `mm_vision_select_layer`
-1; `vision_select`), the `mlp_downsample` projector
(196 tokens per frame), a Llama LLM, 8 frames per call and NaVILA's prompt and action parser.

Faithful to AnjieCheng/NaVILA (`navila_trainer.py`, `base_projector.py`):
- frames: every step's RGB frame is kept; a call sees 7 history frames at
  `np.linspace(0, n - 1, 7, endpoint=False, dtype=int)` of the past frames plus the current one,
  front-padded with black frames to 8, resized bicubic to 384 x 384, mean = std = 0.5;
- `mlp_downsample`: zero-pad 27x27 -> 28x28 (bottom row, right column), concatenate each 2x2 block
  (top-left, top-right, bottom-left, bottom-right) into 4608 channels, tokens in column-major block
  order, LayerNorm, Linear(4608 -> H), GELU, Linear(H -> H);
- llama_3 chat template, one `<image>` per frame, greedy decoding (32 new tokens), and the answer
  parsed as "stop" / "is move forward N cm" / "is turn left|right N degree", N snapped to 25 cm /
  15 degree multiples and executed as primitive steps (the first now, the rest queued).
Pruning acts on the 196 post-projector tokens per frame; the attention signal is summed over each
2x2 block. Upstream sends `None` to the simulator when no pattern matches; here that is STOP.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn
from transformers import DynamicCache, LlamaConfig, LlamaForCausalLM, PreTrainedTokenizerBase, SiglipVisionConfig

from pruners import LLMPruner, Pruner, TokenBatch, build_pruner

from .base import Backend, CallRecord, register_backend
from .checkpoints import (
    dtype_of,
    fill_unused_norms,
    load_strict,
    materialize_buffers,
    read_config,
    read_safetensors,
    remap,
    seeded,
    write_safetensors,
)
from .compat import RELEASED_SIGLIP_PREFIX, released_siglip_keys
from .frames import FrameCache
from .llm import LayerwiseLM
from .tokenizer import build_tiny_tokenizer
from .vision import SiglipTower

SYSTEM = (
    "You are a helpful language and vision assistant. You are able to understand the visual content that the user "
    "provides, and assist the user with a variety of tasks using natural language."
)
QUESTION = (
    "Imagine you are a robot programmed for navigation tasks. You have been given a video of historical observations "
    '{history}, and current observation <image>\n. Your assigned task is: "{instruction}" Analyze this series of '
    "images to decide your next action, which could be turning left or right by a specific degree, moving forward a "
    "certain distance, or stop if the task is completed."
)
IMAGE_TOKEN = "<image>"
_PATTERNS = [
    (0, re.compile(r"\bstop\b", re.I)),
    (1, re.compile(r"\bis move forward\b", re.I)),
    (2, re.compile(r"\bis turn left\b", re.I)),
    (3, re.compile(r"\bis turn right\b", re.I)),
]

PRESETS = {
    "tiny": dict(
        vision=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=3, num_attention_heads=2),
        llm=dict(
            hidden_size=64, intermediate_size=128, num_hidden_layers=4, num_attention_heads=4, num_key_value_heads=2
        ),
    ),
    "small": dict(
        vision=dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=13, num_attention_heads=12),
        llm=dict(
            hidden_size=1024,
            intermediate_size=3584,
            num_hidden_layers=12,
            num_attention_heads=16,
            num_key_value_heads=4,
        ),
    ),
    "full": dict(  # SigLIP-so400m (27 layers) and Llama-3-8B
        vision=dict(hidden_size=1152, intermediate_size=4304, num_hidden_layers=27, num_attention_heads=16),
        llm=dict(
            hidden_size=4096,
            intermediate_size=14336,
            num_hidden_layers=32,
            num_attention_heads=32,
            num_key_value_heads=8,
            vocab_size=128257,
        ),
    ),
}


def parse_navila(text: str) -> list[int]:
    """NaVILA's answer -> primitive VLN-CE actions: "stop" -> [0]; "is move forward N cm" -> N/25
    forward steps (N not a multiple of 25 snaps to the nearest of 25/50/75; default 25); "is turn
    left|right N degree" -> N/15 turns (snapping to 15/30/45; default 15). No match -> [0]."""
    for action, pattern in _PATTERNS:
        if pattern.search(text):
            break
    else:
        return [0]
    if action == 0:
        return [0]
    if action == 1:
        m = re.search(r"move forward (\d+) cm", text)
        amount, unit, choices = (int(m.group(1)) if m else 25), 25, (25, 50, 75)
    else:
        m = re.search(rf"turn {'left' if action == 2 else 'right'} (\d+) degree", text)
        amount, unit, choices = (int(m.group(1)) if m else 15), 15, (15, 30, 45)
    if amount % unit:
        amount = min(choices, key=lambda c: abs(c - amount))
    return [action] * max(1, amount // unit)


SELECT_LAYERS = (-2, -1)  # `mm_vision_select_layer`s the tower runs: hidden_states[-2] (NaVILA's) or the last


def vision_select(cfg: dict, source: str) -> int:
    """`mm_vision_select_layer` of a NaVILA config, after checking the fields upstream's vision encoder reads:
    `mm_vision_select_feature` must be `cls_patch` (every token; SigLIP has no class token, and `patch` would
    drop patch 0 of the grid the `mlp_downsample` projector folds 2 x 2) and `mm_use_im_patch_token` false (no
    `<im_patch>` token, no resized embeddings). Missing fields and other values raise, naming the field."""
    for name in ("mm_vision_select_layer", "mm_vision_select_feature", "mm_use_im_patch_token"):
        if name not in cfg:
            raise KeyError(f"{source}: {name} is missing (NaVILA's releases set it; its vision encoder reads it)")
    if cfg["mm_vision_select_layer"] not in SELECT_LAYERS:
        raise ValueError(
            f"{source}: mm_vision_select_layer must be one of {SELECT_LAYERS}, got {cfg['mm_vision_select_layer']!r}"
        )
    if cfg["mm_vision_select_feature"] != "cls_patch":
        raise ValueError(
            f"{source}: mm_vision_select_feature must be 'cls_patch' (every SigLIP token), got "
            f"{cfg['mm_vision_select_feature']!r}: 'patch' drops token 0, which the 2 x 2 mlp_downsample grid needs"
        )
    if cfg["mm_use_im_patch_token"] not in (False, None):
        raise ValueError(
            f"{source}: mm_use_im_patch_token must be false (no <im_patch> token here), got {cfg['mm_use_im_patch_token']!r}"
        )
    return int(cfg["mm_vision_select_layer"])


def sample_frames(num_past: int, num_frames: int = 8) -> list[int | None]:
    """Frame indices of one call given `num_past` past frames (the current one is `num_past`):
    front-padded with black frames (None) to `num_frames`, 7 history frames at
    `linspace(0, n - 1, 7, endpoint=False, dtype=int)` of the padded list, then the current frame."""
    frames: list[int | None] = list(range(num_past + 1))
    frames = [None] * max(0, num_frames - len(frames)) + frames
    idx = np.linspace(0, len(frames) - 1, num=num_frames - 1, endpoint=False, dtype=int)
    return [frames[i] for i in idx] + [frames[-1]]


def downsample_2x2(x: Tensor) -> Tensor:
    """`(V, S*S, C)` -> `(V, ceil(S/2)^2, 4C)`: zero-pad to even, concatenate each 2x2 block's
    channels (TL, TR, BL, BR), blocks in column-major order (column pair outermost), as NaVILA."""
    v, n, c = x.shape
    s = round(n**0.5)
    grid = x.view(v, s, s, c)
    if s % 2:
        grid = torch.cat([grid, grid.new_zeros(v, 1, s, c)], dim=1)
        grid = torch.cat([grid, grid.new_zeros(v, s + 1, 1, c)], dim=2)
    h = grid.shape[1] // 2
    blocks = grid.view(v, h, 2, h, 2, c).permute(0, 3, 1, 2, 4, 5)  # (V, col pair, row pair, r, c, C)
    return blocks.reshape(v, h * h, 4 * c)


class DownsampleProjector(nn.Module):
    """NaVILA's `mlp_downsample` (keys `layers.1/2/4.*`)."""

    def __init__(self, vision_hidden: int, hidden: int):
        super().__init__()
        self.layers = nn.Sequential(
            nn.Identity(),
            nn.LayerNorm(4 * vision_hidden),
            nn.Linear(4 * vision_hidden, hidden),
            nn.GELU(),
            nn.Linear(hidden, hidden),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(downsample_2x2(x))


@register_backend("navila")
class NaVILA(Backend):
    """The NaVILA agent: `reset(instruction)` then `act(rgb) -> action id` every step (NaVILA never clears
    its action queue; here each episode starts empty)."""

    MARKERS = (IMAGE_TOKEN,)
    QUEUE_LEAKS = True  # NaVILA's loop keeps an unfinished action queue into the next episode

    MODEL_CACHES = ("_black_tokens",)  # the same for every episode: a black padding frame's features

    def __init__(
        self,
        vision_config: SiglipVisionConfig,
        llm_config: LlamaConfig,
        tokenizer: PreTrainedTokenizerBase,
        pruner: Pruner | None = None,
        num_frames: int = 8,
        max_new_tokens: int = 32,
        vision_select_layer: int = -2,
        vision_attention: str = "sdpa",
    ):
        super().__init__()
        if vision_select_layer not in SELECT_LAYERS:
            raise ValueError(f"vision_select_layer must be one of {SELECT_LAYERS}, got {vision_select_layer!r}")
        self.vision_select_layer = vision_select_layer
        self.vision = SiglipTower(vision_config, skip_last=vision_select_layer == -2, attention=vision_attention)
        self.mm_projector = DownsampleProjector(vision_config.hidden_size, llm_config.hidden_size)
        self.llm = LlamaForCausalLM(llm_config)
        self.runner = LayerwiseLM(self.llm)
        self.tokenizer = tokenizer
        self.set_pruner(pruner or build_pruner("none"))
        self.num_frames, self.max_new_tokens = num_frames, max_new_tokens
        self.stop_ids = {tokenizer.convert_tokens_to_ids(t) for t in ("<|eot_id|>", "<|end_of_text|>")}
        self.frames = FrameCache(self._encode, vision_config.image_size)
        self.reset("")

    @classmethod
    def from_preset(cls, preset: str = "tiny", seed: int = 0, pruner: Pruner | None = None, **kwargs) -> "NaVILA":
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}")
        spec = PRESETS[preset]
        tokenizer = build_tiny_tokenizer("llama3")
        vision = SiglipVisionConfig(image_size=384, patch_size=14, vision_use_head=False, **spec["vision"])
        llm = LlamaConfig(
            **{
                **dict(vocab_size=len(tokenizer), rope_theta=500000.0, rms_norm_eps=1e-5, max_position_embeddings=8192),
                **spec["llm"],
            },
            tie_word_embeddings=False,
        )
        with seeded(seed):
            return cls(vision, llm, tokenizer, pruner=pruner, **kwargs).eval()

    @classmethod
    def from_pretrained(
        cls,
        path: str,
        pruner: Pruner | None = None,
        dtype: str | torch.dtype = "float16",
        device: str = "cpu",
        **kwargs,
    ) -> "NaVILA":
        """Load a released NaVILA folder (in float16 unless `dtype` says otherwise: the authors' loader,
        `llava/model/builder.py`): `config.json` (`model_type: llava_llama`) with `llm/`
        (Llama weights and tokenizer), `vision_tower/` (SigLIP) and `mm_projector/`
        (`layers.1/2/4.*`) subfolders, without hub access."""
        from transformers import AutoTokenizer

        cfg = read_config(path)
        if cfg.get("model_type") != "llava_llama":
            raise ValueError(f"{path}/config.json: model_type must be 'llava_llama', got {cfg.get('model_type')!r}")
        proj = read_config(f"{path}/mm_projector")
        if proj.get("mm_projector_type") != "mlp_downsample":
            raise ValueError(
                f"{path}/mm_projector: mm_projector_type must be 'mlp_downsample', "
                f"got {proj.get('mm_projector_type')!r}"
            )
        vision = SiglipVisionConfig(
            **{
                **{
                    k: v
                    for k, v in read_config(f"{path}/vision_tower").items()
                    if k not in ("architectures", "model_type", "torch_dtype", "transformers_version")
                },
                "vision_use_head": False,
            }
        )
        llm = LlamaConfig(
            **{
                k: v
                for k, v in read_config(f"{path}/llm").items()
                if k not in ("architectures", "model_type", "torch_dtype", "transformers_version")
            }
        )
        try:
            tokenizer = AutoTokenizer.from_pretrained(f"{path}/llm", local_files_only=True)
        except (OSError, ValueError) as err:
            raise FileNotFoundError(f"no tokenizer in {path}/llm (NaVILA keeps it next to the LLM weights)") from err
        kwargs.setdefault("num_frames", cfg.get("num_video_frames", 8))
        kwargs.setdefault("vision_select_layer", vision_select(cfg, f"{path}/config.json"))
        with torch.device("meta"):
            model = cls(vision, llm, tokenizer, pruner=pruner, **kwargs)
        dt = dtype_of(dtype)
        parts = [
            ("llm", model.llm, ()),
            ("vision_tower", model.vision.vision_tower, ("post_layernorm.weight", "post_layernorm.bias")),
            ("mm_projector", model.mm_projector, ()),
        ]
        for sub, module, ignore in parts:
            state = {
                k: v.to(dt)
                for k, v in read_safetensors(f"{path}/{sub}").items()
                if not k.startswith(RELEASED_SIGLIP_PREFIX + "head.")
            }  # the pooling head is unused
            if sub == "vision_tower":
                state = remap(state, released_siglip_keys())
            load_strict(module, state, f"{path}/{sub}", ignore_missing=ignore)
        fill_unused_norms(model, dt)
        materialize_buffers(model)
        return model.to(device).eval()

    def save_pretrained(self, folder: str | Path, max_shard_bytes: int = 2**30) -> None:
        """Write the released NaVILA layout: `config.json` plus `llm/` (Llama weights and tokenizer),
        `vision_tower/` and `mm_projector/` (`layers.1/2/4.*`) subfolders."""
        folder = Path(folder)
        subs = {"llm": self.llm, "vision_tower": self.vision.vision_tower, "mm_projector": self.mm_projector}
        for name, module in subs.items():
            state = {k: v.detach() for k, v in module.state_dict().items()}
            if name == "vision_tower":  # the released (transformers 4.x) key names
                state = remap(state, [(dst, src) for src, dst in released_siglip_keys()])
            write_safetensors(state, folder / name, max_shard_bytes)
        self.llm.config.save_pretrained(folder / "llm")
        self.vision.config.save_pretrained(folder / "vision_tower")
        projector = {"architectures": ["MultimodalProjector"], "mm_projector_type": "mlp_downsample"}
        (folder / "mm_projector" / "config.json").write_text(json.dumps({**projector, "model_type": "v2l_projector"}))
        self.tokenizer.save_pretrained(folder / "llm")
        config = {
            "architectures": ["LlavaLlamaModel"],
            "model_type": "llava_llama",
            "llm_cfg": {"architectures": ["LlamaForCausalLM"], "model_type": "llama"},
            "vision_tower_cfg": {"architectures": ["SiglipVisionModel"], "model_type": "siglip_vision_model"},
            "mm_projector_cfg": projector,
            "hidden_size": self.llm.config.hidden_size,
            "mm_hidden_size": self.vision.config.hidden_size,
            "image_aspect_ratio": "resize",
            "num_video_frames": self.num_frames,
            "mm_vision_select_layer": self.vision_select_layer,
            "mm_vision_select_feature": "cls_patch",
            "mm_use_im_start_end": False,
            "mm_use_im_patch_token": False,
            "model_dtype": "torch.float32",
        }
        (folder / "config.json").write_text(json.dumps(config, indent=2))

    def set_pruner(self, pruner: Pruner) -> None:
        """Use `pruner` from the next call on."""
        super().set_pruner(pruner)
        if "attention" in pruner.requires:
            self.__dict__.pop("_black_tokens", None)

    def llm_tokens_per_frame(self, in_llm: bool) -> int:
        side = -(-(self.vision.config.image_size // self.vision.config.patch_size) // 2)  # 2x2 downsampling
        return side * side

    def _encode(self, pixels: Tensor) -> tuple[Tensor, Tensor | None]:
        feats, att = self.vision.encode(pixels.to(self.device), attention="attention" in self.pruner.requires)
        tokens = self.mm_projector(feats)  # (V, 196, H)
        if att is not None:
            att = downsample_2x2(att.unsqueeze(-1)).sum(dim=-1)  # attention received by each 2x2 block
        return tokens, att

    def prompt_text(self) -> str:
        question = QUESTION.format(history="<image>\n" * (self.num_frames - 1), instruction=self.instruction)
        return (
            f"<|begin_of_text|><|start_header_id|>system<|end_header_id|>\n\n{SYSTEM}<|eot_id|>"
            f"<|start_header_id|>user<|end_header_id|>\n\n{question}<|eot_id|>"
            f"<|start_header_id|>assistant<|end_header_id|>\n\n"
        )

    def prompt_ids(self) -> list[int | None]:
        """Token ids with None at each `<image>`, chunked as NaVILA's `tokenizer_image_token`
        (each chunk tokenized on its own; a BOS the tokenizer adds is kept once)."""
        chunks = [self.tokenizer(c).input_ids for c in self.prompt_text().split(IMAGE_TOKEN)]
        bos = self.tokenizer.bos_token_id
        offset = 1 if chunks[0] and chunks[0][0] == bos else 0
        ids: list[int | None] = chunks[0][:offset]
        for k, chunk in enumerate(chunks):
            if k:
                ids.append(None)
            ids.extend(chunk[offset:])
        return ids

    @torch.no_grad()
    def call(self) -> list[int]:
        current = len(self.frames) - 1
        slots = sample_frames(current, self.num_frames)
        real = [i for i in slots if i is not None]
        enc = self.frames.tokens(real)
        n = enc.features.shape[1]
        black = self._black(n) if None in slots else None
        feats = torch.stack([enc.features[real.index(i)] if i is not None else black[0] for i in slots])
        att = None
        if enc.attention is not None:
            att = torch.stack([enc.attention[real.index(i)] if i is not None else black[1] for i in slots])
        per_frame = [feats[i] for i in range(self.num_frames)]
        info = {}
        if not isinstance(self.pruner, LLMPruner) and self.pruner.name != "none" and self.pruner.keep_for(n) < n:
            batch = TokenBatch(
                feats[-1:],
                attention=None if att is None else att[-1:],
                history=feats[None, :-1],
                history_attention=None if att is None else att[None, :-1],
                text=self.instruction_embeds(),
                grid=(round(n**0.5), round(n**0.5)),
            )
            sel = self.pruner.select(batch)
            cur, hist = sel.gather(batch)
            frame_of = sel.history[0] // n
            per_frame = [hist[0][frame_of == f] for f in range(self.num_frames - 1)] + [cur[0]]
            info = {"kept_current": sel.current[0].tolist(), "kept_history": sel.history[0].tolist()}
        embeds, visual = self._splice(per_frame)
        in_llm = self.pruner.in_llm
        pruner = self.pruner if in_llm and self.pruner.keep_for(n) < n else None
        self.runner.reset()
        cache = DynamicCache()
        logits = self.runner.forward(embeds, cache, pruner, visual, self.num_frames)
        self.last_logits = logits.float()
        out = []
        for _ in range(self.max_new_tokens):
            token = logits.argmax(dim=-1)
            if int(token) in self.stop_ids:
                break
            out.append(int(token))
            logits = self.runner.forward(self.llm.get_input_embeddings()(token).unsqueeze(0), cache, pruner)
        text = self.tokenizer.decode(out, skip_special_tokens=True).strip()
        self.last_call = CallRecord(self.step_id, slots[:-1], embeds.shape[1], text, **info)
        if not any(pattern.search(text) for _, pattern in _PATTERNS):
            self.fallback("unparsed_answer")  # upstream's parser fails on it; here: STOP
        return parse_navila(text)

    def _black(self, n: int) -> tuple[Tensor, Tensor | None]:
        """Tokens of a black frame (cached per model)."""
        if not hasattr(self, "_black_tokens"):
            size = self.vision.config.image_size
            pixels = torch.full((1, 3, size, size), -1.0)
            feats, att = self._encode(pixels)
            self._black_tokens = (feats[0], None if att is None else att[0])
        return self._black_tokens

    def _splice(self, per_frame: list[Tensor]) -> tuple[Tensor, Tensor]:
        """Prompt embeddings `(1, L, H)` with frame f's tokens at the f-th `<image>`, and the
        positions of all visual tokens `(V,)`."""
        emb = self.llm.get_input_embeddings()
        parts, visual, run, length = [], [], [], 0
        frames = iter(per_frame)
        for t in self.prompt_ids() + [None]:
            if t is not None:
                run.append(t)
                continue
            parts.append(emb(torch.tensor(run, dtype=torch.long, device=self.device)))
            length += len(run)
            run = []
            tokens = next(frames, None)
            if tokens is not None:
                parts.append(tokens.to(emb.weight.dtype))
                visual.append(torch.arange(length, length + tokens.shape[0], device=self.device))
                length += tokens.shape[0]
        return torch.cat(parts).unsqueeze(0), torch.cat(visual)

"""StreamVLN-like agent on transformers: SigLIP tower, `mlp2x_gelu` projector, Qwen2 LLM, the
StreamVLN prompt, 32-step windows with 8 sampled history frames, KV cache within a window, and a
vision-side pruner between the tower and the projector.

Faithful to InternRobotics/StreamVLN (`streamvln_eval.py`, `stream_video_vln.py`):
- frame -> bicubic 384 x 384 -> SigLIP (last layer and head removed) -> 729 x 1152 features ->
  projector -> bilinear 27x27 -> 14x14 pooling (196 tokens; `spatial_pool: none` keeps 729);
- the window's first call: system turn, user turn with the instruction, at steps > 0
  " These are your historical observations <memory>." with 8 frames `slice(0, t, t // 8)`, then
  " you can see <image>." (upstream draws the phrase at random from 7; we keep the first, as its
  real-robot agent does) and an empty assistant turn; later calls "you can see <image>.";
- greedy decoding until `<|im_end|>`, actions parsed with `STOP|↑|←|→` (none -> STOP).
When a pruner keeps fewer than all tokens, the kept tokens (original order) replace the pooled grid;
it selects on the tower features (`prune_at: pre_projector`) or on the projected tokens
(`post_projector`, where DivPrune's upstream code prunes; always for a pruner whose inputs are LLM-space,
`Pruner.projected`: CDPruner, FastVID). The kept tokens are renumbered contiguously
(as upstream) or, with `keep_positions`, keep the RoPE positions they have in the unpruned prompt
(counted on the tower's unpooled grid), so the text after them does not move.
Upstream crashes when a window's first call does not fall on a multiple of 32 (its `<memory>` then
has no frames, InternRobotics/StreamVLN#80); here history is sampled from that call's step instead.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from transformers import (
    DynamicCache,
    GenerationConfig,
    PreTrainedTokenizerBase,
    Qwen2Config,
    Qwen2ForCausalLM,
    SiglipVisionConfig,
)

from pruners import LLMPruner, Pruner, TokenBatch, build_pruner

from .base import Backend, CallRecord, register_backend
from .checkpoints import (
    SIGLIP_DEFAULTS,
    dtype_of,
    fill_unused_norms,
    load_strict,
    materialize_buffers,
    read_config,
    read_json_file,
    read_safetensors,
    read_tower_config,
    remap,
    seeded,
    siglip_settings,
    write_safetensors,
)
from .compat import RELEASED_SIGLIP_PREFIX, config_value, siglip_key_prefix
from .frames import FrameCache
from .llm import LayerwiseLM
from .tokenizer import build_tiny_tokenizer
from .vision import SiglipTower

SYSTEM = "You are a helpful assistant."
TASK = (
    "You are an autonomous navigation assistant. Your task is to {instruction} Devise an action sequence to "
    "follow the instruction using the four actions: TURN LEFT (←) or TURN RIGHT (→) by 15 degrees, MOVE FORWARD "
    "(↑) by 25 centimeters, or STOP."
)
MEMORY = " These are your historical observations <memory>."
CONJUNCTION = "you can see "
IMAGE_TOKEN, MEMORY_TOKEN = "<image>", "<memory>"
ACTIONS = {"STOP": 0, "↑": 1, "←": 2, "→": 3}  # VLN-CE ids: STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT
_ACTION_RE = re.compile("|".join(re.escape(a) for a in ACTIONS))

PRESETS = {
    # random init, seeded: 729 tokens per frame, a few MB, for tests and the embedded default
    "tiny": dict(
        vision=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2),
        llm=dict(
            hidden_size=64, intermediate_size=128, num_hidden_layers=4, num_attention_heads=4, num_key_value_heads=2
        ),
    ),
    # a few hundred MB in bf16: SigLIP-B-like tower, Qwen2-0.5B-shaped LLM with half its depth
    "small": dict(
        vision=dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12),
        llm=dict(
            hidden_size=896, intermediate_size=4864, num_hidden_layers=12, num_attention_heads=14, num_key_value_heads=2
        ),
    ),
    # the model-zoo agent trained on the embedded benchmark (tools/train_zoo.py): 112 px frames, an 8 x 8
    # patch grid, every 4-step call a window start with 4 memory frames, no pooling, pruned tokens keep
    # their positions (a 3-layer LM trained on whole frames loses its way when later tokens move up)
    "zoo_miniworld": dict(
        image_size=112,
        vision=dict(hidden_size=96, intermediate_size=192, num_hidden_layers=2, num_attention_heads=4),
        llm=dict(
            hidden_size=128, intermediate_size=256, num_hidden_layers=3, num_attention_heads=4, num_key_value_heads=2
        ),
        model=dict(num_history=4, window=4, spatial_pool="none", max_new_tokens=8, keep_positions=True),
    ),
    # the released shapes: SigLIP-so400m (26 of 27 layers), Qwen2-7B
    "full": dict(
        vision=dict(hidden_size=1152, intermediate_size=4304, num_hidden_layers=26, num_attention_heads=16),
        llm=dict(
            hidden_size=3584,
            intermediate_size=18944,
            num_hidden_layers=28,
            num_attention_heads=28,
            num_key_value_heads=4,
            vocab_size=152064,
        ),
    ),
}


# released key prefix -> module prefix (StreamVLN / LLaVA-Video layout); order matters
CHECKPOINT_PREFIXES = [
    ("model.vision_tower.vision_tower." + RELEASED_SIGLIP_PREFIX, "vision.vision_tower." + siglip_key_prefix()),
    ("model.vision_tower.vision_tower.", "vision.vision_tower."),
    ("model.mm_projector.", "mm_projector."),
    ("model.", "llm.model."),
    ("lm_head.", "llm.lm_head."),
]
# the tower settings a hub id stands for (its config.json), for checkpoints whose `mm_vision_tower` is that id
KNOWN_TOWERS = {
    "google/siglip-so400m-patch14-384": dict(
        hidden_size=1152,
        intermediate_size=4304,
        num_hidden_layers=27,
        num_attention_heads=16,
        image_size=384,
        patch_size=14,
    )
}
TOWER_FOLDER = "siglip_vision_tower"  # the tower folder `save_pretrained` writes for the authors' loader
QWEN_FIELDS = (
    "hidden_size",
    "intermediate_size",
    "num_hidden_layers",
    "num_attention_heads",
    "num_key_value_heads",
    "vocab_size",
    "max_position_embeddings",
    "rope_theta",
    "rms_norm_eps",
    "tie_word_embeddings",
    "hidden_act",
)
# required besides QWEN_FIELDS: every released config.json has them and the authors' code reads them
REQUIRED_FIELDS = ("mm_vision_tower", "mm_projector_type", "mm_spatial_pool_mode")
# this project's fields; the releases have none of them, and then the authors' behaviour holds (their eval's
# `--num_history 8`, 32-step windows `--num_frames 32`, tokens renumbered, global tower attention, no logit
# bias). A config with any of them (one this project wrote) must have all.
PROJECT_FIELDS = {"num_history": 8, "window": 32, "keep_positions": False, "vision_window": None, "stop_bias": 0.0}
TOKENIZER_HELP = (
    "StreamVLN's v1_3 release ships no tokenizer: copy tokenizer.json, tokenizer_config.json, vocab.json, "
    "merges.txt, added_tokens.json and special_tokens_map.json from lmms-lab/LLaVA-Video-7B-Qwen2 into the folder"
)


def stop_token_ids(tokenizer: PreTrainedTokenizerBase) -> list[int]:
    """The ids of the tokens that begin a `STOP` (their text, less a leading space, is a prefix of it)."""
    vocab = tokenizer.get_vocab()
    texts = {i: tokenizer.convert_tokens_to_string([t]).lstrip(" ") for t, i in vocab.items()}
    return sorted(i for i, t in texts.items() if t and "STOP".startswith(t))


def parse_actions(text: str) -> list[int]:
    """Every `STOP|↑|←|→` match in order as VLN-CE action ids; no match -> `[0]` (STOP)."""
    return [ACTIONS[m] for m in _ACTION_RE.findall(text)] or [0]


def user_turn(instruction: str | None, memory: bool) -> str:
    """The user message: the task prompt on a window's first call (with the memory sentence after
    step 0), then the image phrase. `'<instruction>.'` is replaced by the raw instruction, as upstream."""
    text = "" if instruction is None else TASK.format(instruction=instruction) + (MEMORY if memory else "")
    image = f"{CONJUNCTION}{IMAGE_TOKEN}."
    return f"{text} {image}" if text else image


def chat(role: str, content: str) -> str:
    return f"<|im_start|>{role}\n{content}<|im_end|>\n"


def history_indices(step: int, num_history: int) -> list[int]:
    """Frames shown as memory on a window's first call at `step`: `range(0, step, max(step // n, 1))`."""
    return list(range(0, step, max(step // num_history, 1))) if step > 0 else []


def tower_settings(cfg: dict, path: str | Path, vision_tower: str | None = None) -> tuple[dict, str]:
    """The SigLIP tower's settings and the file (or id) they come from. `vision_tower`, else the config's
    `mm_vision_tower`, names the tower: a folder with a config.json (as the authors' loader reads it: a path,
    relative to the working directory; then the folder of that name inside the checkpoint, where
    `save_pretrained` writes it), else a hub id of `KNOWN_TOWERS`, else (for `mm_vision_tower` only) the
    config's own `vision_config`. Anything else raises: the head count and input size are never guessed."""
    name = vision_tower or cfg["mm_vision_tower"]
    if not isinstance(name, str) or not name:
        raise ValueError(f"{Path(path) / 'config.json'}: mm_vision_tower must name the SigLIP tower, got {name!r}")
    for folder in (Path(name), Path(path) / Path(name).name):
        if (folder / "config.json").is_file():
            return read_tower_config(folder), str(folder / "config.json")
    if name in KNOWN_TOWERS:
        return KNOWN_TOWERS[name], f"the known config of {name}"
    if vision_tower is None and isinstance(cfg.get("vision_config"), dict):
        return cfg["vision_config"], f"{Path(path) / 'config.json'} vision_config"
    field = "vision_tower" if vision_tower else f"{Path(path) / 'config.json'}: mm_vision_tower"
    raise ValueError(
        f"{field} {name!r} is neither a SigLIP folder with a config.json (looked in {Path(name)} and "
        f"{Path(path) / Path(name).name}) nor a known hub id ({', '.join(KNOWN_TOWERS)}); pass "
        "vision_tower=<the tower folder> (model.vision_tower=...)"
    )


def eos_ids(cfg: dict, path: str | Path) -> set[int]:
    """The checkpoint's end-of-sequence ids, read as transformers' `generate` reads them:
    `generation_config.json` if the folder has one, else config.json's `eos_token_id` (an int or a list)."""
    gen = Path(path) / "generation_config.json"
    source, where = (read_json_file(gen, "a generation config"), gen) if gen.is_file() else (cfg, "config.json")
    ids = source.get("eos_token_id") if isinstance(source, dict) else None
    ids = [] if ids is None else [ids] if isinstance(ids, int) else ids
    if not isinstance(ids, list) or not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in ids):
        raise ValueError(
            f"{where}: eos_token_id must be a token id or a list of them, got {source.get('eos_token_id')!r}"
        )
    return set(ids)


@dataclass
class Window:
    """State of one 32-step window: the KV cache (or the token embeddings to re-prefill)."""

    cache: DynamicCache | None = None
    embeds: list[Tensor] = field(default_factory=list)
    offsets: list[Tensor] = field(default_factory=list)  # each part's position offsets (see `embed_prompt`)
    pending: Tensor | None = None  # the last generated token, not yet in the cache


@register_backend("streamvln")
class StreamVLN(Backend):
    """The StreamVLN agent: `reset(instruction)` then `act(rgb) -> action id` every step."""

    MARKERS = (IMAGE_TOKEN, MEMORY_TOKEN)

    EPISODE_STATE = (*Backend.EPISODE_STATE, "win")

    def __init__(
        self,
        vision_config: SiglipVisionConfig,
        llm_config: Qwen2Config,
        tokenizer: PreTrainedTokenizerBase,
        pruner: Pruner | None = None,
        spatial_pool: str = "bilinear",
        num_history: int = 8,
        window: int = 32,
        max_new_tokens: int = 16,
        kv_cache: bool = True,
        prune_at: str = "pre_projector",
        keep_positions: bool = False,
        vision_window: int | None = None,
        stop_bias: float = 0.0,
        vision_attention: str = "sdpa",
    ):
        super().__init__()
        if spatial_pool not in ("bilinear", "none"):
            raise ValueError(f"spatial_pool must be 'bilinear' or 'none', got {spatial_pool!r}")
        if prune_at not in ("pre_projector", "post_projector"):
            raise ValueError(f"prune_at must be 'pre_projector' or 'post_projector', got {prune_at!r}")
        self.prune_at = prune_at
        self.vision = SiglipTower(vision_config, window=vision_window, attention=vision_attention)
        self.mm_projector = nn.Sequential(
            nn.Linear(vision_config.hidden_size, llm_config.hidden_size),
            nn.GELU(),
            nn.Linear(llm_config.hidden_size, llm_config.hidden_size),
        )
        self.llm = Qwen2ForCausalLM(llm_config)
        self.runner = LayerwiseLM(self.llm)
        self.tokenizer = tokenizer
        self.tokenizer.add_tokens([IMAGE_TOKEN, MEMORY_TOKEN], special_tokens=True)
        self.image_id, self.memory_id = tokenizer.convert_tokens_to_ids([IMAGE_TOKEN, MEMORY_TOKEN])
        self.end_id = tokenizer.convert_tokens_to_ids("<|im_end|>")
        self.stop_ids = {self.end_id}
        self.stop_bias, self._stop_ids = float(stop_bias), None  # `stop_bias`: added to the STOP-starting logits
        self.spatial_pool, self.num_history, self.window_size = spatial_pool, num_history, window
        self.max_new_tokens, self.kv_cache, self.keep_positions = max_new_tokens, kv_cache, bool(keep_positions)
        self.set_pruner(pruner or build_pruner("none"))
        self.grid = vision_config.image_size // vision_config.patch_size
        self.frames = FrameCache(self._encode, vision_config.image_size)
        self.reset("")

    @classmethod
    def from_preset(
        cls,
        preset: str = "tiny",
        seed: int = 0,
        pruner: Pruner | None = None,
        vision: dict | None = None,
        llm: dict | None = None,
        **kwargs,
    ) -> "StreamVLN":
        """Random-init model of a named size (`tiny`, `small`, `full`, `zoo_miniworld`), seeded; a
        preset's own backend settings (e.g. the zoo's window) come before `kwargs`, its tower shape
        and input size before `vision` (e.g. `{"num_hidden_layers": 1, "image_size": 168}`), its LM
        shape before `llm` (e.g. `{"hidden_size": 192, "num_hidden_layers": 4}`)."""
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}")
        spec = PRESETS[preset]
        tokenizer = build_tiny_tokenizer()
        tower = {**spec["vision"], **(vision or {})}
        size = tower.pop("image_size", spec.get("image_size", 384))
        if not (isinstance(size, int) and size >= 14):  # (size // 14)^2 patches, as SigLIP's 384 px -> 27 x 27
            raise ValueError(f"vision image_size must be an int >= the patch size 14, got {size!r}")
        vision = SiglipVisionConfig(image_size=size, patch_size=14, vision_use_head=False, **tower)
        kwargs = {**spec.get("model", {}), **kwargs}
        llm_kw = dict(vocab_size=len(tokenizer) + 2, max_position_embeddings=32768, rope_theta=1e6, rms_norm_eps=1e-6)
        llm = Qwen2Config(**{**llm_kw, **spec["llm"], **(llm or {})}, tie_word_embeddings=False)
        with seeded(seed):
            model = cls(vision, llm, tokenizer, pruner=pruner, **kwargs).eval()
        return model

    @classmethod
    def from_pretrained(
        cls,
        path: str,
        pruner: Pruner | None = None,
        dtype: str | torch.dtype = "bfloat16",
        device: str = "cpu",
        vision_tower: str | None = None,
        **kwargs,
    ) -> "StreamVLN":
        """Load a released StreamVLN folder (config.json with `model_type: llava_qwen`, safetensors
        with `model.vision_tower.vision_tower.vision_model.*`, `model.mm_projector.{0,2}.*`,
        `model.layers.*`, `lm_head.*`, and the Qwen2 tokenizer files) without hub access.

        Every field the releases carry is required (`QWEN_FIELDS`, `REQUIRED_FIELDS`); `PROJECT_FIELDS`
        take the authors' defaults when all are absent. The tower's settings come from `tower_settings`
        (`vision_tower`: a SigLIP folder or hub id in place of `mm_vision_tower`, as the authors'
        `--vision_tower_path`). Decoding stops at `<|im_end|>` and at the checkpoint's eos ids
        (`generation_config.json`, else config.json)."""
        from transformers import AutoTokenizer

        cfg = read_config(path)
        source = f"{Path(path) / 'config.json'}"
        if cfg.get("model_type") != "llava_qwen":
            raise ValueError(f"{source}: model_type must be 'llava_qwen', got {cfg.get('model_type')!r}")
        missing = [k for k in (*QWEN_FIELDS, *REQUIRED_FIELDS) if k not in cfg]
        if missing:
            raise ValueError(
                f"{source}: missing field(s) {', '.join(missing)} (every released StreamVLN config has them)"
            )
        if cfg["mm_projector_type"] != "mlp2x_gelu":
            raise ValueError(f"{source}: mm_projector_type must be 'mlp2x_gelu', got {cfg['mm_projector_type']!r}")
        if cfg.get("use_sliding_window"):
            raise ValueError(f"{source}: use_sliding_window true is not supported (the releases use full attention)")
        own = [k for k in PROJECT_FIELDS if k in cfg]
        if own and len(own) < len(PROJECT_FIELDS):
            absent = [k for k in PROJECT_FIELDS if k not in cfg]
            raise ValueError(
                f"{source}: has this project's field(s) {', '.join(own)} but not {', '.join(absent)}; a checkpoint "
                "written by this project has all of them, a released one none"
            )
        tensors = read_safetensors(path)
        vprefix = "model.vision_tower.vision_tower.vision_model."
        if vprefix + "embeddings.patch_embedding.weight" not in tensors:
            raise KeyError(f"checkpoint {path} has no vision tower weights (expected keys {vprefix}*)")
        settings, where = tower_settings(cfg, path, vision_tower)
        vision = SiglipVisionConfig(**siglip_settings(tensors, vprefix, settings, where), vision_use_head=False)
        llm = Qwen2Config(**{k: cfg[k] for k in QWEN_FIELDS})
        try:
            tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
        except (OSError, ValueError) as err:
            raise FileNotFoundError(f"no tokenizer in {path}: {TOKENIZER_HELP}") from err
        pool = cfg["mm_spatial_pool_mode"]
        kwargs.setdefault("spatial_pool", "none" if pool is None else pool)
        for key, default in PROJECT_FIELDS.items():
            kwargs.setdefault(key, cfg.get(key, default))
        with torch.device("meta"):
            model = cls(vision, llm, tokenizer, pruner=pruner, **kwargs)
        dt = dtype_of(dtype)
        state = {k: v.to(dt) for k, v in remap(tensors, CHECKPOINT_PREFIXES).items()}
        load_strict(model, state, path, ignore_missing=("post_layernorm.weight", "post_layernorm.bias"))
        fill_unused_norms(model, dt)
        materialize_buffers(model)
        model.stop_ids |= eos_ids(cfg, path)
        return model.to(device).eval()

    def checkpoint_state(self) -> dict[str, Tensor]:
        """The weights under the released key names (what `from_pretrained` reads)."""
        inverse = [(dst, src) for src, dst in CHECKPOINT_PREFIXES]
        return remap({k: v.detach() for k, v in self.state_dict().items()}, inverse)

    def save_pretrained(self, folder: str | Path, max_shard_bytes: int = 2**30, tower: str | None = None) -> None:
        """Write the weights, config, generation config and the offline tokenizer in the released StreamVLN
        layout, readable by the authors' loader as it is. `tower` is `mm_vision_tower`; by default the tower
        folder `siglip_vision_tower/` is written too (SigLIP config and weights, one layer deeper than the
        model: the authors' loader drops the last) and `mm_vision_tower` is its absolute path (their loader
        resolves it from its working directory; `from_pretrained` also finds it in a moved checkpoint).
        `vision_config` repeats the tower settings; `PROJECT_FIELDS` are this project's fields."""
        folder = Path(folder)
        llm, vision = self.llm.config, self.vision.config
        settings = {k: getattr(vision, k) for k in (*KNOWN_TOWERS[next(iter(KNOWN_TOWERS))], *SIGLIP_DEFAULTS)}
        if tower is None:
            tower = str((folder / TOWER_FOLDER).resolve())
            self.save_tower(folder / TOWER_FOLDER, settings)
        config = {
            "architectures": ["LlavaQwenForCausalLM"],
            "model_type": "llava_qwen",
            **{k: config_value(llm, k) for k in QWEN_FIELDS},
            "eos_token_id": self.end_id,
            "torch_dtype": "float32",
            "mm_vision_tower": tower,
            "vision_config": settings,
            "mm_hidden_size": vision.hidden_size,
            "mm_projector_type": "mlp2x_gelu",
            "mm_spatial_pool_mode": self.spatial_pool,
            "mm_spatial_pool_stride": None,
            "mm_vision_select_layer": -2,
            "mm_vision_select_feature": "patch",
            "mm_patch_merge_type": "flat",
            "mm_tunable_parts": "mm_vision_tower,mm_mlp_adapter,mm_language_model",
            "image_aspect_ratio": "anyres_max_9",
            "num_history": self.num_history,
            "num_future_steps": 4,
            "window": self.window_size,
            "keep_positions": self.keep_positions,
            "vision_window": self.vision.window,
            "stop_bias": self.stop_bias,
            "tokenizer_model_max_length": 32768,
            "tokenizer_padding_side": "right",
            "use_mm_proj": True,
        }
        write_safetensors(self.checkpoint_state(), folder, max_shard_bytes)
        (folder / "config.json").write_text(json.dumps(config, indent=2))
        GenerationConfig(eos_token_id=sorted(self.stop_ids), pad_token_id=self.tokenizer.pad_token_id).save_pretrained(
            folder
        )
        build_tiny_tokenizer().save_pretrained(folder)

    def save_tower(self, folder: Path, settings: dict) -> None:
        """The SigLIP tower folder the authors' loader reads before it drops the tower's last layer: config and
        weights with one layer more than this model's (a copy of its last, never run)."""
        prefix = "model.vision_tower.vision_tower."
        state = {k[len(prefix) :]: v for k, v in self.checkpoint_state().items() if k.startswith(prefix)}
        last = settings["num_hidden_layers"] - 1
        layer = f"{RELEASED_SIGLIP_PREFIX}encoder.layers.{last}."
        state.update(
            {
                k.replace(layer, f"{RELEASED_SIGLIP_PREFIX}encoder.layers.{last + 1}."): v.clone()
                for k, v in state.items()
                if k.startswith(layer)
            }
        )
        config = {
            "architectures": ["SiglipVisionModel"],
            "model_type": "siglip_vision_model",
            **settings,
            "num_hidden_layers": last + 2,
            "num_channels": 3,
        }
        folder.mkdir(parents=True, exist_ok=True)
        write_safetensors(state, folder)
        (folder / "config.json").write_text(json.dumps(config, indent=2))

    def set_pruner(self, pruner: Pruner) -> None:
        """Use `pruner` from the next call on (weights and caches are untouched)."""
        if pruner.in_llm and not self.kv_cache:
            raise ValueError(f"in-LLM pruner {pruner.name!r} needs kv_cache: true (it prunes inside the LM's calls)")
        super().set_pruner(pruner)

    # -- episode state -------------------------------------------------------------------------
    def reset(self, instruction: str) -> None:
        """Start an episode."""
        super().reset(instruction)
        self.win = Window()

    def act(self, rgb) -> int:
        """Observe one RGB frame (see `Backend.act`) and return the next action id."""
        action = super().act(rgb)
        if self.step_id % self.window_size == 0:
            self.win = Window()
        return action

    def llm_tokens_per_frame(self, in_llm: bool) -> int:
        pooled = self.spatial_pool != "none" and not in_llm
        side = -(-self.grid // 2) if pooled else self.grid
        return side * side

    # -- one model call ------------------------------------------------------------------------
    def _encode(self, pixels: Tensor) -> tuple[Tensor, Tensor | None]:
        need = "attention" in self.pruner.requires
        return self.vision.encode(pixels.to(self.device), attention=need)

    def visual_tokens(self, current: int, history: list[int]) -> tuple[Tensor, Tensor | None, dict]:
        """LLM-space tokens of the current frame `(n, H)` and the memory `(m, H)` (or None)."""
        cur = self.frames.tokens([current])
        hist = self.frames.tokens(history) if history else None
        n = cur.features.shape[1]
        if isinstance(self.pruner, LLMPruner) and self.pruning(n):  # every token enters the LLM, unpooled
            img = self.mm_projector(cur.features[0])
            mem = None if hist is None else self.mm_projector(hist.features.flatten(0, 1))
            return img, mem, {}
        if self.pruning(n):
            # select on the projected tokens: DivPrune's upstream place, and where a method's inputs are LLM-space
            post = self.prune_at == "post_projector" or self.pruner.projected
            cur_f = self.mm_projector(cur.features) if post else cur.features
            hist_f = None if hist is None else (self.mm_projector(hist.features) if post else hist.features)
            batch = TokenBatch(
                cur_f,
                attention=cur.attention,
                history=None if hist_f is None else hist_f.unsqueeze(0),
                history_attention=None if hist is None or hist.attention is None else hist.attention.unsqueeze(0),
                text=self.instruction_embeds(),
                grid=(self.grid, self.grid),
            )
            sel = self.pruner.select(batch)
            kept_cur, kept_hist = sel.gather(batch)
            img = kept_cur[0] if post else self.mm_projector(kept_cur[0])
            mem = None if kept_hist is None else (kept_hist[0] if post else self.mm_projector(kept_hist[0]))
            info = {
                "kept_current": sel.current[0].tolist(),
                "kept_history": None if sel.history is None else sel.history[0].tolist(),
            }
            return img, mem, info
        img = self.pool(self.mm_projector(cur.features))[0]
        mem = None if hist is None else self.pool(self.mm_projector(hist.features)).flatten(0, 1)
        return img, mem, {}

    def pruning(self, n: int) -> bool:
        """Whether the pruner removes any of a frame's `n` tokens (ratio 0 and `none` do not)."""
        return self.pruner.name != "none" and self.pruner.keep_for(n) < n

    def pool(self, x: Tensor) -> Tensor:
        """`(V, 729, H)` -> bilinear 27x27 -> 14x14 -> `(V, 196, H)`; identity for `spatial_pool: none`."""
        if self.spatial_pool == "none":
            return x
        v, _, h = x.shape
        side = -(-self.grid // 2)
        grid = x.view(v, self.grid, self.grid, h).permute(0, 3, 1, 2)
        return F.interpolate(grid, size=(side, side), mode="bilinear").permute(0, 2, 3, 1).reshape(v, side * side, h)

    def prompt_text(self, first: bool, memory: bool) -> str:
        text = chat("system", SYSTEM) if first else ""
        text += chat("user", user_turn(self.instruction if first else None, memory))
        return text + chat("assistant", "")

    def embed_prompt(
        self, text: str, image: Tensor, memory: Tensor | None, kept: dict | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Tokenize `text` and splice the visual tokens at `<image>` / `<memory>`: embeddings
        `(1, L, H)`, the indices of the visual tokens `(V,)` and the position offsets `(L,)`.
        Offsets count `0..L-1`, unless `kept` gives, for `"image"` / `"memory"`, the unpruned indices
        `(k,)` of the given tokens and the unpruned count: then every token gets the offset it has
        in the unpruned prompt (the pruned tokens leave gaps)."""
        ids = torch.tensor(self.tokenizer(text, add_special_tokens=False).input_ids, device=self.device)
        emb = self.llm.get_input_embeddings()
        parts, visual, offsets, start, length, origin = [], [], [], 0, 0, 0
        for pos in ((ids == self.image_id) | (ids == self.memory_id)).nonzero().flatten().tolist():
            name = "image" if ids[pos] == self.image_id else "memory"
            tokens = image if name == "image" else memory
            parts += [emb(ids[start:pos]), tokens]
            offsets.append(torch.arange(origin, origin + pos - start, device=self.device))
            length, origin = length + pos - start, origin + pos - start
            visual.append(torch.arange(length, length + tokens.shape[0], device=self.device))
            index, count = (kept or {}).get(name, (None, tokens.shape[0]))
            offsets.append(origin + (visual[-1] - length if index is None else torch.as_tensor(index).to(self.device)))
            length, origin = length + tokens.shape[0], origin + count
            start = pos + 1
        parts.append(emb(ids[start:]))
        offsets.append(torch.arange(origin, origin + ids.numel() - start, device=self.device))
        embeds = torch.cat([p.to(emb.weight.dtype) for p in parts]).unsqueeze(0)
        return embeds, torch.cat(visual), torch.cat(offsets)

    def kept_layout(self, info: dict, history: list[int]) -> dict | None:
        """`embed_prompt`'s `kept` for a pruned call (`visual_tokens`' info) when the model keeps the
        pruned tokens' positions (`keep_positions`), else None."""
        if not self.keep_positions or "kept_current" not in info:
            return None
        n = self.grid**2
        kept = {"image": (torch.tensor(info["kept_current"], dtype=torch.long), n)}
        if info.get("kept_history") is not None:
            kept["memory"] = (torch.tensor(info["kept_history"], dtype=torch.long), n * len(history))
        return kept

    @torch.no_grad()
    def call(self) -> list[int]:
        """Run the model on the latest frame and return the parsed actions."""
        current = len(self.frames) - 1
        first = self.win.cache is None and not self.win.embeds
        history = history_indices(current, self.num_history) if first else []
        if first and current % self.window_size:
            self.fallback("window_start_off_grid")  # upstream's memory is empty here (#80); history from this step
        image, memory, info = self.visual_tokens(current, history)
        kept = self.kept_layout(info, history)
        new, visual, offsets = self.embed_prompt(self.prompt_text(first, bool(history)), image, memory, kept)
        if self.win.pending is not None:
            new = torch.cat([self.llm.get_input_embeddings()(self.win.pending).unsqueeze(0), new], dim=1)
            visual, offsets = visual + 1, torch.cat([offsets.new_zeros(1), offsets + 1])
        generated = self.generate(new, visual, 1 + len(history), offsets)
        text = self.tokenizer.decode(generated)
        self.last_call = CallRecord(self.step_id, history, new.shape[1], text, **info)
        return parse_actions(text)

    def generate(self, new: Tensor, visual: Tensor, num_frames: int, offsets: Tensor | None = None) -> list[int]:
        """Greedy decoding after prefilling `new` `(1, L, H)` (visual tokens at `visual`, position
        offsets `offsets`, see `embed_prompt`), `stop_bias` added to the logits of the tokens that
        begin a STOP; keeps the window state. An in-LLM pruner prunes the prefill's visual tokens."""
        offsets = torch.arange(new.shape[1], device=new.device) if offsets is None else offsets
        win = self.win
        in_llm = self.pruner.in_llm
        pruner = self.pruner if in_llm and self.pruning(self.grid**2) else None
        if self.kv_cache:
            if win.cache is None:
                win.cache = DynamicCache()
                self.runner.reset()
            logits = self.runner.forward(new, win.cache, pruner, visual, num_frames, offsets)
        else:
            win.embeds.append(new)
            win.offsets.append(offsets)
            logits = self._reprefill()
        self.last_logits = logits.float()  # next-token logits after this call's prefill
        out = []
        for _ in range(self.max_new_tokens):
            if self.stop_bias:
                logits = logits.clone()
                self._stop_ids = self._stop_ids or stop_token_ids(self.tokenizer)
                logits[..., self._stop_ids] += self.stop_bias
            token = logits.argmax(dim=-1)  # (1,)
            out.append(int(token))
            if out[-1] in self.stop_ids or len(out) == self.max_new_tokens:
                break
            step = self.llm.get_input_embeddings()(token).unsqueeze(0)
            if self.kv_cache:
                logits = self.runner.forward(step, win.cache, pruner)
            else:
                win.embeds.append(step)
                win.offsets.append(offsets.new_zeros(1))
                logits = self._reprefill()
        win.pending = torch.tensor(out[-1:], device=self.device)
        return out

    def _reprefill(self) -> Tensor:
        """Without a KV cache: prefill the whole window again (each part's offsets after the last)."""
        win, parts, base = self.win, [], 0
        for offsets in win.offsets:
            parts.append(base + offsets)
            base += int(offsets[-1]) + 1
        self.runner.reset()
        return self.runner.forward(torch.cat(win.embeds, dim=1), DynamicCache(), positions=torch.cat(parts))

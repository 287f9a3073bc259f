"""Reading released checkpoint folders offline: config.json, (sharded) safetensors, key remapping
with strict missing / unexpected key reports; seeded random initialisation of the presets."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor, nn


@contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Seed torch and draw weights inside the block with one intra-op thread (the caller's count is
    restored after): with two threads, the second thread's chunk of SigLIP's truncated-normal
    patch-embedding draw came out ~1e-5 off in some processes, so only
    the seed decides a preset's weights."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(seed)
        yield
    finally:
        torch.set_num_threads(threads)


def read_config(folder: str | Path) -> dict:
    """`folder/config.json` as a dict; a missing file names the expected path."""
    path = Path(folder) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"expected a checkpoint config at {path} (download the checkpoint folder there)")
    cfg = read_json_file(path, "a checkpoint config")
    if not isinstance(cfg, dict):
        raise ValueError(f"{path}: not a checkpoint config (a JSON object), got a JSON {type(cfg).__name__}")
    return cfg


def read_json_file(path: Path, what: str):
    """The JSON value of `path`; a file that is not valid JSON raises, naming the file, the line and `what` it holds."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not {what} (not UTF-8 text: {err.reason} at byte {err.start})") from None
    except json.JSONDecodeError as err:
        raise ValueError(
            f"{path}: not {what} (invalid JSON at line {err.lineno}, column {err.colno}: {err.msg})"
        ) from None


def read_safetensors(folder: str | Path) -> dict[str, Tensor]:
    """All tensors of `folder/model.safetensors` or of the shards listed in
    `folder/model.safetensors.index.json`."""
    folder = Path(folder)
    index = folder / "model.safetensors.index.json"
    if index.is_file():
        data = read_json_file(index, "a safetensors index")
        if not isinstance(data, dict) or not isinstance(data.get("weight_map"), dict):
            raise ValueError(f"{index}: not a safetensors index (expected an object with a 'weight_map' object)")
        shards = sorted(set(data["weight_map"].values()))
        outside = [s for s in shards if not isinstance(s, str) or Path(s).name != s]
        if outside:
            raise ValueError(
                f"{index}: shard names must be file names inside the checkpoint folder, got {outside[0]!r}"
            )
    elif (folder / "model.safetensors").is_file():
        shards = ["model.safetensors"]
    else:
        raise FileNotFoundError(f"expected {index} or {folder / 'model.safetensors'} (the checkpoint's weights)")
    tensors: dict[str, Tensor] = {}
    for shard in shards:
        if not (folder / shard).is_file():
            raise FileNotFoundError(f"shard {folder / shard} listed in {index} is missing")
        try:
            tensors.update(load_file(folder / shard))
        except (SafetensorError, OSError, ValueError) as err:
            raise ValueError(f"{folder / shard}: not a readable safetensors file ({err}); download it again") from None
    return tensors


def write_safetensors(tensors: dict[str, Tensor], folder: str | Path, max_shard_bytes: int = 2**30) -> None:
    """Write `tensors` as HF-style shards `model-0000i-of-0000n.safetensors` plus the index."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    shards: list[dict[str, Tensor]] = [{}]
    size = 0
    for name in sorted(tensors):
        t = tensors[name].contiguous()
        if shards[-1] and size + t.numel() * t.element_size() > max_shard_bytes:
            shards.append({})
            size = 0
        shards[-1][name] = t
        size += t.numel() * t.element_size()
    weight_map = {}
    for i, shard in enumerate(shards, 1):
        fname = f"model-{i:05d}-of-{len(shards):05d}.safetensors"
        save_file(shard, folder / fname, metadata={"format": "pt"})
        weight_map.update({k: fname for k in shard})
    total = sum(t.numel() * t.element_size() for t in tensors.values())
    (folder / "model.safetensors.index.json").write_text(
        json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map}, indent=2)
    )


def remap(tensors: dict[str, Tensor], prefixes: list[tuple[str, str]]) -> dict[str, Tensor]:
    """Rename keys by the first matching `(checkpoint prefix, module prefix)`; others are kept as is."""
    out = {}
    for key, value in tensors.items():
        for src, dst in prefixes:
            if key.startswith(src):
                key = dst + key[len(src) :]
                break
        out[key] = value
    return out


def load_strict(module: nn.Module, state: dict[str, Tensor], source: str, ignore_missing: tuple[str, ...] = ()) -> None:
    """Load `state` into `module`; missing or unexpected keys raise a `KeyError` listing them."""
    own = module.state_dict()
    missing = sorted(k for k in own if k not in state and not k.endswith(ignore_missing))
    unexpected = sorted(k for k in state if k not in own)
    if missing or unexpected:
        raise KeyError(
            f"checkpoint {source} does not match the model: missing keys {missing[:20]}"
            f"{' ...' if len(missing) > 20 else ''}, unexpected keys {unexpected[:20]}"
            f"{' ...' if len(unexpected) > 20 else ''}"
        )
    bad = [k for k in state if tuple(state[k].shape) != tuple(own[k].shape)]
    if bad:
        raise ValueError(
            f"checkpoint {source}: shape mismatch for {bad[:10]}: "
            + ", ".join(f"{k} {tuple(state[k].shape)} vs model {tuple(own[k].shape)}" for k in bad[:3])
        )
    # tensors read from a file sit at its offsets, not 64-byte aligned: CPU kernels then take other paths
    # and the loaded model's outputs drift from the saved one's by float rounding; aligned copies match
    state = {k: v if v.data_ptr() % 64 == 0 else v.clone() for k, v in state.items()}
    module.load_state_dict(state, strict=False, assign=any(p.is_meta for p in module.parameters()))


# SigLIP config fields a released tower config may omit: the defaults of transformers' `SiglipVisionConfig` and
# of the authors' own `SigLipVisionConfig` (LLaVA-NeXT `siglip_encoder.py`), which read the same file
SIGLIP_DEFAULTS = {"layer_norm_eps": 1e-6, "hidden_act": "gelu_pytorch_tanh"}


def read_tower_config(folder: str | Path) -> dict:
    """The vision settings in a SigLIP tower folder's config.json (a full SigLIP config's `vision_config`)."""
    cfg = read_config(folder)
    if cfg.get("model_type") == "siglip":
        cfg = cfg.get("vision_config")
        if not isinstance(cfg, dict):
            raise ValueError(f"{Path(folder) / 'config.json'}: a 'siglip' config needs a 'vision_config' object")
    return cfg


def siglip_settings(tensors: dict[str, Tensor], prefix: str, settings: dict, source: str) -> dict:
    """`SiglipVisionConfig` fields for the weights under `prefix`: the sizes come from the weights and
    must agree with `settings` (a tower config: its depth may count the one layer the release drops);
    the head count and the image size are not in the weights and must be in `settings`; the layer-norm
    eps and activation default as `SIGLIP_DEFAULTS`. Errors name `source` (where `settings` came from)."""
    patch = tensors[prefix + "embeddings.patch_embedding.weight"]  # (D, 3, p, p)
    pos = tensors[prefix + "embeddings.position_embedding.weight"]  # (N, D)
    layers = {
        int(k[len(prefix) + len("encoder.layers.") :].split(".")[0])
        for k in tensors
        if k.startswith(prefix + "encoder.layers.")
    }
    side = round(pos.shape[0] ** 0.5)
    weights = dict(
        hidden_size=patch.shape[0],
        patch_size=patch.shape[-1],
        intermediate_size=tensors[prefix + "encoder.layers.0.mlp.fc1.weight"].shape[0],
        num_hidden_layers=max(layers) + 1,
    )
    for key, value in weights.items():
        given = settings.get(key)
        allowed = (value, value + 1) if key == "num_hidden_layers" else (value,)
        if given is not None and given not in allowed:
            raise ValueError(f"{source}: {key} is {given!r}, but the checkpoint's weights have {value}")
    missing = [k for k in ("num_attention_heads", "image_size") if k not in settings]
    if missing:
        raise ValueError(f"{source}: no {' or '.join(missing)} (not in the weights); the tower config must give them")
    heads, image_size = settings["num_attention_heads"], settings["image_size"]
    if not isinstance(heads, int) or heads < 1 or weights["hidden_size"] % heads:
        raise ValueError(f"{source}: num_attention_heads {heads!r} must divide hidden_size {weights['hidden_size']}")
    if not isinstance(image_size, int) or image_size // weights["patch_size"] != side:
        raise ValueError(
            f"{source}: image_size {image_size!r} with patch {weights['patch_size']} does not give the weights' "
            f"{side}x{side} grid"
        )
    extra = {k: settings.get(k, v) for k, v in SIGLIP_DEFAULTS.items()}
    return {**weights, "num_attention_heads": heads, "image_size": image_size, **extra}


def fill_unused_norms(module: nn.Module, dtype: torch.dtype) -> None:
    """Give LayerNorms a release may omit because they are unused (SigLIP's `post_layernorm`) and
    that are still on the meta device identity weights (ones / zeros); other meta parameters raise."""
    for name, p in list(module.named_parameters()):
        if not p.is_meta:
            continue
        owner, attr = name.rsplit(".", 1)
        if "post_layernorm" not in owner:
            raise RuntimeError(f"parameter {name} was not loaded")
        value = torch.ones if attr == "weight" else torch.zeros
        setattr(module.get_submodule(owner), attr, nn.Parameter(value(p.shape, dtype=dtype)))


def materialize_buffers(module: nn.Module, device: torch.device | str = "cpu") -> None:
    """After loading into a model built on the meta device, rebuild the non-persistent buffers that
    checkpoints do not carry: rotary `inv_freq` and SigLIP's `position_ids`. Others raise."""
    for name, sub in module.named_modules():
        if getattr(sub, "inv_freq", None) is not None and sub.inv_freq.is_meta:
            with torch.device(device):  # the rotary module as its class builds it (transformers 4.x and 5.x)
                fresh = type(sub)(config=sub.config)
            for key, buffer in fresh.named_buffers(recurse=False):
                sub.register_buffer(key, buffer, persistent=False)
            sub.original_inv_freq, sub.attention_scaling = fresh.original_inv_freq, fresh.attention_scaling
        if getattr(sub, "position_ids", None) is not None and sub.position_ids.is_meta:
            sub.register_buffer(
                "position_ids", torch.arange(sub.position_ids.shape[-1], device=device).expand(1, -1), persistent=False
            )
    left = [n for n, b in module.named_buffers() if b.is_meta]
    if left:
        raise RuntimeError(f"buffers still on the meta device after loading: {left}")


def dtype_of(name: str | torch.dtype) -> torch.dtype:
    if isinstance(name, torch.dtype):
        return name
    table = {
        "float32": torch.float32,
        "fp32": torch.float32,
        "bfloat16": torch.bfloat16,
        "bf16": torch.bfloat16,
        "float16": torch.float16,
        "fp16": torch.float16,
    }
    if name not in table:
        raise ValueError(f"dtype must be one of {sorted(table)}, got {name!r}")
    return table[name]

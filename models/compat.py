"""What differs between the transformers majors this project supports (4.54+ and 5.x), in one place.

Decoder layers: 5.x names the KV-cache argument `cache` (4.x and early 5.x: `past_key_values`);
`cache_argument` reads it off the layer's signature.

Configs: 5.x keeps `rope_theta` in `config.rope_parameters` (the constructors take `rope_theta` in both);
`config_value` reads a field the way a released config.json writes it.

SigLIP: transformers 4.x nests the tower's modules under `SiglipVisionModel.vision_model` (state-dict keys
`vision_model.*`, the layout every released checkpoint uses); 5.x holds `embeddings`, `encoder` and
`post_layernorm` on the model itself (keys without the prefix)."""

from __future__ import annotations

import functools
import inspect

import torch
from torch import nn
from transformers import SiglipVisionConfig, SiglipVisionModel

RELEASED_SIGLIP_PREFIX = "vision_model."  # SigLIP tower keys in released checkpoints (and in transformers 4.x)


@functools.cache
def siglip_key_prefix() -> str:
    """The prefix of `SiglipVisionModel`'s own state-dict keys in the installed transformers."""
    config = SiglipVisionConfig(hidden_size=8, intermediate_size=8, num_hidden_layers=1, num_attention_heads=1)
    with torch.device("meta"):
        keys = SiglipVisionModel(config).state_dict()
    return RELEASED_SIGLIP_PREFIX if next(iter(keys)).startswith(RELEASED_SIGLIP_PREFIX) else ""


def siglip_body(tower: SiglipVisionModel) -> nn.Module:
    """The module that holds the tower's `embeddings`, `encoder` and `post_layernorm`."""
    return tower.vision_model if siglip_key_prefix() else tower


def released_siglip_keys() -> list[tuple[str, str]]:
    """`remap` prefixes from a released SigLIP state dict to the installed `SiglipVisionModel`'s keys."""
    return [(RELEASED_SIGLIP_PREFIX, siglip_key_prefix())]


def config_value(config, field: str):
    """A config field under its released config.json name (`rope_theta` lives in `rope_parameters` in 5.x)."""
    if field == "rope_theta" and getattr(config, "rope_parameters", None):
        return config.rope_parameters["rope_theta"]
    return getattr(config, field)


@functools.cache
def cache_argument(layer_class: type) -> str:
    """The name under which a decoder layer class's `forward` takes the KV cache."""
    return "cache" if "cache" in inspect.signature(layer_class.forward).parameters else "past_key_values"

"""FLOP counts against the analytic formula (tiny configs), FlopCounterMode vs fvcore, meta-device full preset."""

import pytest
import torch
from torch import nn

from models import build_backend
from profiling.flops import count_flops, fvcore_flops, llm_prefill, step_flops


def vision_flops(cfg, layers):
    n, d, i, p = (cfg.image_size // cfg.patch_size) ** 2, cfg.hidden_size, cfg.intermediate_size, cfg.patch_size
    per_layer = 4 * n * d * d + 2 * n * n * d + 2 * n * d * i
    return 2 * (n * 3 * p * p * d + layers * per_layer)


def llm_flops(cfg, length):
    h, i, hd = cfg.hidden_size, cfg.intermediate_size, cfg.hidden_size // cfg.num_attention_heads
    kv = cfg.num_key_value_heads * hd
    per_layer = 2 * length * h * h + 2 * length * h * kv + 2 * length * length * h + 3 * length * h * i
    return 2 * (cfg.num_hidden_layers * per_layer + h * cfg.vocab_size)


def test_streamvln_tiny_matches_analytic_formula():
    m = build_backend("streamvln", preset="tiny")
    f = step_flops("streamvln", "tiny", visual_tokens=200, text_tokens=30)
    assert f["vision"] == vision_flops(m.vision.config, m.vision.config.num_hidden_layers)
    h, dv = m.llm.config.hidden_size, m.vision.config.hidden_size
    assert f["projector"] == 2 * 200 * (dv * h + h * h)
    assert f["llm"] == llm_flops(m.llm.config, 230)
    assert f["total"] == f["vision"] + f["projector"] + f["llm"] and f["pruner"] == 0


def test_navila_tiny_skips_its_unused_last_vision_layer():
    m = build_backend("navila", preset="tiny")
    f = step_flops("navila", "tiny", visual_tokens=8 * 196, text_tokens=40)
    assert f["vision"] == vision_flops(m.vision.config, m.vision.config.num_hidden_layers - 1)
    assert f["llm"] == llm_flops(m.llm.config, 8 * 196 + 40)


def test_pruning_cuts_llm_flops_and_counts_the_pruner():
    full = step_flops("streamvln", "tiny", 9 * 729, 40)
    pruned = step_flops("streamvln", "tiny", 9 * 72, 40, pruner="ours")
    assert pruned["llm"] < full["llm"] / 5 and pruned["pruner"] > 0


class _Prefill(nn.Module):
    def __init__(self, lm):
        super().__init__()
        self.lm = lm

    def forward(self, h):
        rope = (torch.zeros(1, h.shape[1], 16), torch.zeros(1, h.shape[1], 16))
        for layer in self.lm.model.layers:
            h = layer(h, attention_mask=None, position_embeddings=rope)
        return self.lm.lm_head(self.lm.model.norm(h[:, -1]))


def test_fvcore_agrees_with_flop_counter_and_misses_no_matmul():
    m = build_backend("streamvln", preset="tiny")
    h = torch.zeros(1, 50, m.llm.config.hidden_size)
    total, unsupported = fvcore_flops(_Prefill(m.llm).eval(), (h,))
    matmul_like = [
        op for op in unsupported if any(s in op for s in ("mm", "matmul", "linear", "conv", "attention", "einsum"))
    ]
    assert not matmul_like, matmul_like
    with torch.device("meta"):
        meta = build_backend("streamvln", preset="tiny")
    assert total == count_flops(lambda: llm_prefill(meta.llm, 50, "meta"))
    assert count_flops(lambda: llm_prefill(m.llm, 50, "cpu")) < total  # real CPU tensors hide SDPA


@pytest.mark.slow
def test_full_preset_on_meta_device():
    f = step_flops("streamvln", "full", visual_tokens=9 * 196, text_tokens=64)
    assert 5e11 < f["vision"] < 8e11  # SigLIP-so400m, 26 layers, 729 tokens
    assert 2e13 < f["llm"] < 3e13  # Qwen2-7B prefill of 1828 tokens
    with pytest.raises(ValueError, match="visual_tokens"):
        step_flops("streamvln", "tiny", -1, 0)


def layer_flops(cfg, length):
    h, i, hd = cfg.hidden_size, cfg.intermediate_size, cfg.hidden_size // cfg.num_attention_heads
    kv = cfg.num_key_value_heads * hd
    return 2 * (2 * length * h * h + 2 * length * h * kv + 2 * length * length * h + 3 * length * h * i)


@pytest.mark.parametrize(
    "name, kwargs",
    [
        ("fastv", {"agg_layer": 2}),
        ("sparsevlm", {"layers": [0, 1, 2]}),
        ("sparsevlm", {"layers": [1, 2, 3], "recycle": False}),
    ],
)
def test_in_llm_pruners_count_every_layer_at_its_own_length(name, kwargs):
    from pruners import build_pruner

    m = build_backend("streamvln", preset="tiny")
    pruner = build_pruner(name, ratio=0.9, **kwargs)
    v, t = 9 * 729, 40
    f = step_flops("streamvln", "tiny", v, t, pruner=pruner, num_frames=9)
    counts = dict(zip(pruner.llm_layers, pruner.visual_counts(v, 9)))
    lengths, cur = [], v
    for layer in range(m.llm.config.num_hidden_layers):
        lengths.append(t + cur)
        cur = counts.get(layer, cur)
    cfg = m.llm.config
    assert f["llm"] == sum(layer_flops(cfg, n) for n in lengths) + 2 * cfg.hidden_size * cfg.vocab_size
    assert lengths[-1] < lengths[0] / 5 and f["llm"] < step_flops("streamvln", "tiny", v, t)["llm"]


@pytest.mark.parametrize("name, kwargs", [("fastv", {"agg_layer": 2}), ("sparsevlm", {"layers": [0, 1, 2]})])
def test_visual_counts_match_what_the_layer_runner_prefills(name, kwargs):
    from profiling.flops import prefill_lengths
    from pruners import build_pruner

    pruner = build_pruner(name, ratio=0.9, **kwargs)
    m = build_backend("streamvln", preset="tiny", pruner=pruner)
    seen = []
    for layer in m.llm.model.layers:
        layer.register_forward_pre_hook(lambda mod, args: seen.append(args[0].shape[1]))
    m.reset("walk to the red box")
    m.act(torch.randint(0, 255, (64, 64, 3), dtype=torch.uint8).numpy())
    depth = len(m.llm.model.layers)
    visual = 729  # the first call: the current frame only, unpooled for an in-LLM pruner
    expect = prefill_lengths(pruner, depth, visual, m.last_call.prompt_tokens - visual, 1)
    assert seen[:depth] == expect and expect[-1] < expect[0]


def test_a_two_stage_method_counts_its_measured_in_llm_lengths_and_refuses_unmeasured_ones():
    from pruners import build_pruner

    m = build_backend("streamvln", preset="tiny")
    pruner = build_pruner("prunevid", ratio=0.9, llm_layer=1)
    v, t = 500, 40
    with pytest.raises(ValueError, match="run a prefill with 500 visual tokens first"):
        step_flops("streamvln", "tiny", v, t, pruner=pruner)
    pruner.measured[v] = (120,)  # what a prefill of 500 visual tokens left after layer 1
    f = step_flops("streamvln", "tiny", v, t, pruner=pruner)
    cfg = m.llm.config
    lengths = [t + v, t + v] + [t + 120] * (cfg.num_hidden_layers - 2)
    assert f["llm"] == sum(layer_flops(cfg, n) for n in lengths) + 2 * cfg.hidden_size * cfg.vocab_size
    assert f["pruner"] > 0  # its pre-LLM stage is counted too

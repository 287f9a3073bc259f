"""The registered peer methods (FasterVLM, CDPruner, DyCoke, FastVID, PruneVid, HoliTom, MustDrop): each equals its
pure function on the clip it is given, its budget mapping and short-clip rules, and its wiring in both backends."""

import numpy as np
import pytest
import torch

from models import build_backend
from pruners import TokenBatch, build_pruner
from pruners.cdpruner import cdpruner_dpp_select, cdpruner_relevance
from pruners.dycoke import dycoke_ttm
from pruners.fastervlm import fastervlm_select
from pruners.fastvid import fastvid_select
from pruners.holitom import holitom_select
from pruners.mustdrop import mustdrop_spatial_merge
from pruners.prunevid import prunevid_select

NEW = ["fastervlm", "cdpruner", "dycoke", "fastvid", "prunevid", "holitom", "mustdrop"]
LLM_STAGE = {
    "prunevid": {"llm_layer": 1},
    "holitom": {"llm_layer": 1},
    "mustdrop": {"llm_layers": [0, 1]},
}  # 4-layer LMs


def clip(gen, t=8, n=81, d=12):
    frames = torch.randn(t + 1, n, d, generator=gen, dtype=torch.float64)
    att = torch.rand(t + 1, n, generator=gen, dtype=torch.float64)
    text = torch.randn(1, 5, d, generator=gen, dtype=torch.float64)
    batch = TokenBatch(
        frames[-1:], attention=att[-1:], history=frames[None, :-1] if t else None,
        history_attention=att[None, :-1] if t else None, text=text, grid=(9, 9),
    )  # fmt: skip
    return frames, att, text, batch


def whole(sel, batch):
    n = batch.features.shape[1]
    t = batch.num_history
    kept = sel.current[0] + t * n if sel.history is None else torch.cat([sel.history[0], sel.current[0] + t * n])
    cur, hist = sel.gather(batch)
    tokens = cur[0] if hist is None else torch.cat([hist[0], cur[0]])
    return kept, tokens


def test_fastervlm_is_the_top_k_of_the_tower_attention_per_frame(gen):
    frames, att, _, batch = clip(gen)
    sel = build_pruner("fastervlm", ratio=0.9).select(batch)  # per_frame by default in its config; pooled here
    want = fastervlm_select(att[-1][None, None], 8)[0]
    assert sel.current[0].tolist() == want.tolist()
    per = build_pruner("fastervlm", ratio=0.9, history_budget="per_frame").select(batch)
    hist = torch.cat([fastervlm_select(att[f][None], 8) + f * 81 for f in range(8)])
    assert per.history[0].tolist() == hist.tolist()


def test_cdpruner_relevance_is_the_instruction_against_the_tokens_and_none_is_the_plain_dpp(gen):
    frames, _, text, batch = clip(gen, t=0)
    sel = build_pruner("cdpruner", ratio=0.9).select(batch)
    rel = cdpruner_relevance(frames[-1:], text)
    assert sel.current[0].tolist() == sorted(cdpruner_dpp_select(frames[-1:], rel, 8)[0].tolist())
    plain = build_pruner("cdpruner", ratio=0.9, relevance="none").select(batch)
    assert plain.current[0].tolist() == sorted(cdpruner_dpp_select(frames[-1:], torch.ones(1, 81), 8)[0].tolist())
    with pytest.raises(ValueError, match="needs TokenBatch fields \\['text'\\]"):
        build_pruner("cdpruner", ratio=0.9).select(TokenBatch(frames[-1:]))
    with pytest.raises(ValueError, match="LLM space"):
        build_pruner("cdpruner", ratio=0.9).select(TokenBatch(frames[-1:], text=torch.randn(1, 3, 7)))
    with pytest.raises(ValueError, match="relevance must be one of"):
        build_pruner("cdpruner", relevance="clip")


@pytest.mark.parametrize("t", [4, 5, 8])
def test_dycoke_is_its_temporal_merge_and_keeps_the_current_view_of_an_odd_clip(gen, t):
    frames, _, _, batch = clip(gen, t=t)
    kept, tokens = whole(build_pruner("dycoke", ratio=0.8).select(batch), batch)
    want = dycoke_ttm(frames, keep=16).sort().values
    if (t + 1) % 2:  # upstream drops the last frame of an odd clip: here it is the current view, kept whole
        want = torch.cat([want, torch.arange(t * 81, (t + 1) * 81)])
    assert kept.tolist() == want.tolist()
    assert torch.equal(tokens, frames.flatten(0, 1)[kept])


@pytest.mark.parametrize("t", [0, 3])
def test_dycoke_keeps_a_clip_too_short_for_it_whole(gen, t):
    _, _, _, batch = clip(gen, t=t)
    sel = build_pruner("dycoke", ratio=0.9).select(batch)
    assert sel.current.shape == (1, 81) and (t == 0 or sel.history.shape == (1, 81 * t))


@pytest.mark.parametrize("t", [0, 2, 8])
def test_fastvid_is_its_selection_with_r_equal_to_the_budget(gen, t):
    frames, att, _, batch = clip(gen, t=t)
    kept, tokens = whole(build_pruner("fastvid", ratio=0.8).select(batch), batch)
    want, merged = fastvid_select(frames, att, frames.mean(dim=1), 16.5 / 81, min(8, t + 1))
    assert kept.tolist() == want.tolist()
    torch.testing.assert_close(tokens, merged, rtol=0, atol=1e-12)
    assert len(kept) <= 16 * (t + 1)


@pytest.mark.parametrize("keep", [55, 64, 72])  # int(729 * 64 / 729) rounds down to 63
def test_prunevid_keeps_the_budget_of_an_all_dynamic_frame(gen, keep):
    frame = TokenBatch(torch.randn(1, 729, 8, generator=gen, dtype=torch.float64), grid=(27, 27))
    assert build_pruner("prunevid", keep=keep).select(frame).current.shape == (1, keep)


@pytest.mark.parametrize("t", [0, 2, 8])
def test_prunevid_is_its_selection_with_the_budget_as_cluster_ratio(gen, t):
    frames, _, _, batch = clip(gen, t=t)
    frames[2 : t + 1 : 2] = frames[0].clone()  # static positions across some frames
    batch = TokenBatch(frames[-1:], history=frames[None, :-1] if t else None, grid=(9, 9))
    kept, tokens = whole(build_pruner("prunevid", ratio=0.8).select(batch), batch)
    ratio = 0.25 if int((t + 1) * 0.25) >= 1 else 1.0
    want, merged, _ = prunevid_select(frames, ratio, 0.8, 16.5 / 81, min(7, t + 1), spatial_k=7)
    order = want.argsort()
    assert kept.tolist() == want[order].tolist()
    torch.testing.assert_close(tokens, merged[order], rtol=0, atol=1e-12)


@pytest.mark.parametrize("t", [0, 2, 8])
def test_holitom_is_its_selection_with_retain_ratio_k_over_n(gen, t):
    frames, att, _, batch = clip(gen, t=t)
    kept, tokens = whole(build_pruner("holitom", ratio=0.8).select(batch), batch)
    want, merged = holitom_select(frames, att, 15.5 / 81)
    order = want.argsort()
    assert kept.tolist() == want[order].tolist()
    torch.testing.assert_close(tokens, merged[order], rtol=0, atol=1e-12)
    if t == 0:  # one frame, all dynamic: exactly the budget (k / N would round up to k + 1 for some k)
        for ratio in (0.5, 0.7, 0.9, 0.99):
            n = build_pruner("holitom", ratio=ratio).select(
                TokenBatch(torch.randn(1, 729, 4), attention=torch.rand(1, 729))
            )
            assert n.current.shape[1] == build_pruner("holitom", ratio=ratio).keep_for(729)


@pytest.mark.parametrize("ratio, keep", [(0.7, 25), (0.9, 9)])  # 9 x 9 grid, 3 x 3 windows: at least 9 kept
def test_mustdrop_merges_each_frame_to_the_budget_or_the_fewest_its_windows_allow(gen, ratio, keep):
    frames, _, _, batch = clip(gen, t=2)
    kept, tokens = whole(build_pruner("mustdrop", ratio=ratio, llm_layers=[]).select(batch), batch)
    idx, merged = mustdrop_spatial_merge(frames, (3, 3), 0.6, keep, (9, 9))
    want = (idx + torch.arange(3)[:, None] * 81).flatten()
    order = want.argsort()
    assert kept.tolist() == want[order].tolist()
    torch.testing.assert_close(tokens, merged.flatten(0, 1)[order], rtol=0, atol=1e-12)
    small = TokenBatch(frames[-1:, :64], grid=(8, 8))  # window auto: 2 x 2 on a grid 3 does not divide
    assert build_pruner("mustdrop", ratio=0.9, llm_layers=[]).select(small).current.shape == (1, 16)
    with pytest.raises(ValueError, match="window"):
        build_pruner("mustdrop", window=[2, 2, 2])


def rgb(n, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(n)]


@pytest.mark.slow
@pytest.mark.parametrize("name", NEW)
@pytest.mark.parametrize("backend", ["streamvln", "navila"])
def test_every_new_pruner_drives_both_backends(name, backend):
    kw = dict(window=4, max_new_tokens=3) if backend == "streamvln" else dict(max_new_tokens=2)
    pruner = build_pruner(name, ratio=0.8, **LLM_STAGE.get(name, {}))
    m = build_backend(backend, preset="tiny", seed=1, pruner=pruner, **kw)
    m.reset("Walk past the table and stop at the door.")
    actions = [m.act(f) for f in rgb(6)]
    assert all(a in (0, 1, 2, 3) for a in actions)
    call = m.last_call
    assert call.kept_current is not None and call.kept_current == sorted(set(call.kept_current))


def test_cdpruner_in_streamvln_selects_projected_tokens_by_the_instruction():
    m = build_backend("streamvln", preset="tiny", seed=2, window=8, max_new_tokens=2,
                      pruner=build_pruner("cdpruner", ratio=0.9))  # fmt: skip
    m.reset("Walk past the table and stop at the door.")
    m.act(rgb(1)[0])
    with torch.no_grad():
        feats = m.mm_projector(m.frames.tokens([0]).features)
        ids = m.tokenizer("Walk past the table and stop at the door.", add_special_tokens=False).input_ids
        text = m.llm.get_input_embeddings()(torch.tensor([ids]))
        want = build_pruner("cdpruner", ratio=0.9).select(TokenBatch(feats, text=text)).current[0]
    assert m.last_call.kept_current == want.tolist()


@pytest.mark.parametrize("backend", ["streamvln", "navila"])
def test_dycoke_selects_the_visual_kv_at_every_decode_step_of_both_backends(backend):
    kw = dict(window=4, max_new_tokens=3, stop_bias=-1e4) if backend == "streamvln" else dict(max_new_tokens=3)
    pruner = build_pruner("dycoke", ratio=0.8, kv_layer=2, kv_threshold=1.0)
    calls, select = [], pruner.decode_select
    pruner.decode_select = lambda a: calls.append(a.numel()) or select(a)
    m = build_backend(backend, preset="tiny", seed=1, pruner=pruner, **kw)
    m.reset("Walk past the table and stop at the door.")
    m.act(rgb(1)[0])
    visual = len(m.last_call.kept_current) + len(m.last_call.kept_history or [])
    steps = 2 if backend == "streamvln" else 3  # 3 new tokens after the prefill (NaVILA also feeds the last one)
    assert calls == [visual] * steps
    with pytest.raises(ValueError, match="kv_layer"):
        build_backend(backend, preset="tiny", pruner=build_pruner("dycoke", kv_layer=9))


def test_a_pooler_importance_is_refused_by_towers_without_a_head():
    for backend in ("streamvln", "navila"):
        m = build_backend(backend, preset="tiny", seed=0)
        with pytest.raises(ValueError, match="pooling head"):
            m.set_pruner(build_pruner("ours", importance="pooler"))

"""Half precision and devices: every backend x pruner kind runs in bfloat16 / float16 and tracks float32."""

import numpy as np
import pytest
import torch

from models import build_backend
from pruners import build_pruner

PRUNERS = [("none", {}), ("ours", {}), ("vispruner", {}), ("sparsevlm", {"layers": [0, 1, 2]}), ("fastv", {})]


def frames(n=3):
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(n)]


def run(backend, name, kwargs, dtype, device="cpu"):
    model = build_backend(backend, preset="tiny", pruner=build_pruner(name, ratio=0.9, **kwargs), max_new_tokens=2)
    model = model.to(device=device, dtype=dtype)
    model.reset("walk to the red box and stop.")
    actions = [model.act(f) for f in frames()]
    return actions, model.last_logits.float().cpu()


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["streamvln", "navila"])
@pytest.mark.parametrize("name, kwargs", PRUNERS)
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_half_precision_runs_and_tracks_float32(backend, name, kwargs, dtype):
    actions, logits = run(backend, name, kwargs, dtype)
    _, ref = run(backend, name, kwargs, torch.float32)
    assert all(a in range(4) for a in actions) and torch.isfinite(logits).all()
    corr = torch.corrcoef(torch.stack([logits.flatten(), ref.flatten()]))[0, 1]
    assert corr > 0.95, f"{backend}/{name} in {dtype}: logits correlate {corr:.3f} with float32"


@pytest.mark.gpu
@pytest.mark.parametrize("backend", ["streamvln", "navila"])
@pytest.mark.parametrize("name, kwargs", PRUNERS)
def test_cuda_bfloat16_matches_cpu(backend, name, kwargs):
    _, logits = run(backend, name, kwargs, torch.bfloat16, "cuda")
    _, ref = run(backend, name, kwargs, torch.float32)
    assert torch.corrcoef(torch.stack([logits.flatten(), ref.flatten()]))[0, 1] > 0.95

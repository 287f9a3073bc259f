"""Pruner benchmark at StreamVLN shapes: every timing below comes from one run, side by side.

    python profiling/bench_pruners.py                      # CPU (and CUDA when present)
    python profiling/bench_pruners.py --repeats 5 --keeps 72

Table 1 times A-MMR (`ours`' selection) per workload against two references measured in the same
run: (a) a naive A-MMR that recomputes every candidate's max similarity to the whole selected set
at each step, and (b) the memory floor of incremental A-MMR, `k` matrix-vector products of the
workload's (M, D) feature matrix. Table 2 times each registered pruner's full step: current frame
(729 x 1152) plus 8 history frames, pooled and per-frame history budgets (clip pruners: their own rule
over the 9 frames, one row); in-LLM pruners (FastV, SparseVLM, PDrop) are timed on their in-LLM work with
text-row attention of a Qwen2-7B-shaped layer.
"""

from __future__ import annotations

import argparse
import platform
import time
from typing import Callable

import torch

from eval.analysis.markdown import markdown_table
from profiling.timers import measure
from pruners import ClipPruner, LLMPruner, TokenBatch, build_pruner, list_pruners
from pruners._common import normalize
from pruners.ours import a_mmr_select, base_importance

N, D, T = 729, 1152, 8
LLM_HEADS, TEXT_TOKENS = 28, 64
EPS32 = torch.finfo(torch.float32).eps
NAIVE_FLOPS = 200e9  # rough CPU rate, only to decide which naive rows to skip


def timed(fn: Callable[[], object], repeats: int, device: torch.device, warmup: int = 1) -> tuple[float, float]:
    """Median and p90 (ms) of `fn` (see `profiling.timers.measure`)."""
    stats = measure(fn, repeats, warmup, device)
    return stats["median_ms"], stats["p90_ms"]


def naive_a_mmr(features: torch.Tensor, importance: torch.Tensor, k: int) -> torch.Tensor:
    """Reference (a): A-MMR recomputing every max similarity to the whole selected set each step.
    features `(M, D)`, importance `(M,)`."""
    normed = normalize(features)
    picks = [int(importance.argmax())]
    taken = torch.zeros(features.shape[0], dtype=torch.bool, device=features.device)
    taken[picks[0]] = True
    for _ in range(1, k):
        distinct = torch.nn.functional.threshold(1 - (normed @ normed[picks].T).amax(dim=1), 64 * EPS32, 0.0)
        p = int(torch.where(taken, float("-inf"), importance * distinct).argmax())
        picks.append(p)
        taken[p] = True
    return torch.tensor(picks)


def matvec_floor(features: torch.Tensor, k: int) -> None:
    """Reference (b): `k` matrix-vector products of the (M, D) matrix."""
    for i in range(k):
        features @ features[i]


def make_batch(device: torch.device, gen: torch.Generator) -> TokenBatch:
    f = torch.randn(1, N, D, generator=gen).to(device)
    h = torch.randn(1, T, N, D, generator=gen).to(device)
    return TokenBatch(
        f,
        attention=torch.rand(1, N, generator=gen).to(device),
        history=h,
        history_attention=torch.rand(1, T, N, generator=gen).to(device),
        text=torch.randn(1, TEXT_TOKENS, D, generator=gen).to(device),  # CDPruner's instruction (its LLM-space proxy)
        grid=(27, 27),
    )


def bench_core(device, keeps, repeats, naive_repeats, naive_limit_s, gen) -> list[str]:
    """Table 1: A-MMR per workload vs (a) and (b); `ours step` = current frame + pooled history."""
    head = ["workload", "greedy steps", "ours median / p90 (ms)", "(a) naive (ms)", "(b) floor (ms)", "(a) / ours"]
    head += ["ours / (b)", "same picks as (a)"]
    rows = []
    cur = torch.randn(N, D, generator=gen).to(device)
    hist = torch.randn(T * N, D, generator=gen).to(device)
    imp_cur, imp_hist = base_importance(cur, cur.mean(0)), base_importance(hist, hist.mean(0))
    for k in keeps:
        parts = {"current 729": [(cur, imp_cur, k)], f"history pooled {T}x{N}": [(hist, imp_hist, k * T)]}
        parts[f"ours step (current + pooled {T}x{N})"] = parts["current 729"] + parts[f"history pooled {T}x{N}"]
        for name, work in parts.items():

            def ours(work=work):
                return [a_mmr_select(f, i, kk) for f, i, kk in work]

            med, p90 = timed(ours, repeats, device)
            fmed, _ = timed(lambda work=work: [matvec_floor(f, kk) for f, _, kk in work], repeats, device)
            est_s = sum(kk * kk / 2 * f.shape[0] * D * 2 for f, _, kk in work) / NAIVE_FLOPS
            if est_s * naive_repeats <= naive_limit_s:
                nmed, _ = timed(
                    lambda work=work: [naive_a_mmr(f, i, kk) for f, i, kk in work], naive_repeats, device, warmup=0
                )
                same = all(
                    torch.equal(a.cpu(), b) for a, b in zip(ours(), [naive_a_mmr(f, i, kk) for f, i, kk in work])
                )
                naive, speed, same = f"{nmed:.0f}", f"{nmed / med:.1f}x", "yes" if same else "NO"
            else:
                naive, speed, same = f"skipped (est. {est_s:.0f} s)", "-", "-"
            steps = sum(kk for _, _, kk in work)
            rows.append([name, steps, f"{med:.1f} / {p90:.1f}", naive, f"{fmed:.1f}", speed, f"{med / fmed:.2f}", same])
    return markdown_table(head, rows)


def bench_pruners(device, names, keeps, repeats, max_call_s, gen) -> list[str]:
    """Table 2: every pruner's step; rows slower than `max_call_s` per call are skipped."""
    batch = make_batch(device, gen)
    rows = []
    length = 3 + (T + 1) * N + TEXT_TOKENS
    hidden = torch.randn(1, length, 256, generator=gen).to(device)
    attn = torch.rand(1, LLM_HEADS, TEXT_TOKENS, length, generator=gen).softmax(-1).to(device)
    keys = torch.randn(1, length, 512, generator=gen).to(device)  # Qwen2-7B: 4 KV heads of 128
    visual = torch.arange(3, 3 + (T + 1) * N, device=device)
    for name in names:
        for budget in ("pooled", "per_frame"):
            for k in keeps:
                p = build_pruner(name, keep=k, history_budget=budget)
                if isinstance(p, LLMPruner):
                    if budget == "per_frame":
                        continue
                    layer = p.llm_layers[0]

                    def step(p=p, layer=layer):
                        p.prepare_llm(hidden, visual, num_frames=T + 1)
                        if p.attention_from == "keys":  # DART: the layer's keys and final-norm states
                            return p.prune_with_keys(layer, keys, hidden, hidden, visual)
                        return p.prune_in_llm(layer, attn, hidden, visual)

                    label = "in-LLM, first stage"
                elif isinstance(p, ClipPruner):  # its own budget over the clip: one row
                    if budget == "per_frame":
                        continue
                    step, label = (lambda p=p: p.select(batch)), "clip (own rule)"
                else:
                    step, label = (lambda p=p: p.select(batch)), budget
                once = time.perf_counter()
                step()
                once = time.perf_counter() - once
                if once > max_call_s:
                    rows.append([name, label, k, f"skipped ({once:.1f} s per call)", "-"])
                    continue
                med, p90 = timed(step, repeats, device)
                rows.append([name, label, k, f"{med:.1f}", f"{p90:.1f}"])
    return markdown_table(["pruner", "history budget", "k per frame", "step median (ms)", "p90 (ms)"], rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="all", help="cpu, cuda or all (cuda only when present)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--naive-repeats", type=int, default=3)
    ap.add_argument("--naive-limit-s", type=float, default=120.0, help="skip naive rows estimated above this")
    ap.add_argument("--keeps", type=int, nargs="+", default=[218, 146, 72])
    ap.add_argument("--pruners", nargs="+", default=[n for n in list_pruners() if n != "none"])
    ap.add_argument("--max-call-s", type=float, default=3.0, help="skip pruner rows slower than this per call")
    ap.add_argument("--skip-core", action="store_true", help="only the per-pruner table")
    args = ap.parse_args()
    devices = [torch.device("cpu")] if args.device in ("cpu", "all") else []
    if args.device in ("cuda", "all") and torch.cuda.is_available():
        devices.append(torch.device("cuda"))
    print(f"torch {torch.__version__}, {platform.processor() or platform.machine()}, threads {torch.get_num_threads()}")
    for device in devices:
        gen = torch.Generator().manual_seed(0)
        name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
        if not args.skip_core:
            print(f"\n### A-MMR vs references on {name} (float32, D={D})\n")
            print("\n".join(bench_core(device, args.keeps, args.repeats, args.naive_repeats, args.naive_limit_s, gen)))
        print(f"\n### Pruner step on {name} (1 current + {T} history frames of {N} x {D}, float32)\n")
        print("\n".join(bench_pruners(device, args.pruners, args.keeps, args.repeats, args.max_call_s, gen)))


if __name__ == "__main__":
    main()

"""The efficiency table (the paper's Table III) for any backend x pruners, measured in one process.

    python profiling/run.py pruners=[none,ours,sparsevlm,divprune,vispruner] ratio=0.9
    python profiling/run.py model=navila model.preset=small repeats=10
    python profiling/run.py model.checkpoint=zoo/streamvln_zoo_miniworld 'pruner_args.sparsevlm.layers=[0,1]'

Inputs are recorded once: the first `steps` frames of an expert rollout in the embedded MiniWorld
benchmark. The measured decision is the call that opens a window at step `steps - 1` (the model's
memory frames, 8 for StreamVLN's presets, plus the current frame; history features come from the
frame cache, the new frame goes through the vision tower). Methods run interleaved (A B C A B C ...)
on one model instance whose pruner is swapped, every call decodes exactly `decode_tokens` tokens,
and the same attention backend serves every method. `pruner_ms` times each vision-side pruner's
selection alone on the measured call's tower features (StreamVLN's memory layout); `prefill_ms` /
`decode_ms` split the LLM's time; TFLOPs count in-LLM pruners layer by layer. `model.device` /
`model.dtype` pick where and in what precision it runs (CUDA events time it on a GPU). Writes
`efficiency.md`, `efficiency.csv` and `efficiency.tex` to `out_dir`.
"""

from __future__ import annotations

import csv
import platform
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from eval.analysis.markdown import markdown_table
from eval.envs.miniworld import MiniWorldVLN, load_miniworld
from eval.loop import model_settings, pruner_settings
from eval.paths import ROOT, project_path
from models import CallRecord, backend_class
from models.checkpoints import dtype_of
from models.streamvln import StreamVLN, history_indices
from profiling.flops import memory_frames, step_flops
from profiling.timers import measure
from pruners import LLMPruner, TokenBatch, build_pruner


def record_frames(steps: int, image_size: int, source: str = "miniworld") -> tuple[str, list]:
    """Instruction and the first `steps` frames of the expert on the first val_unseen episode
    (`source="random"`: seeded uniform noise frames, for machines that cannot render)."""
    episode = load_miniworld("val_unseen", 1)[0]
    if source == "random":
        rng = np.random.default_rng(0)
        return episode.instruction, [rng.integers(0, 256, (image_size, image_size, 3), np.uint8) for _ in range(steps)]
    if source != "miniworld":
        raise ValueError(f"frames must be 'miniworld' or 'random', got {source!r}")
    env = MiniWorldVLN(image_size=image_size)
    frames = [env.reset(episode)]
    while len(frames) < steps:
        frames.append(env.step(env.expert_action()) if not env.done else frames[-1])
    return episode.instruction, frames


def encode_history(model, instruction: str, frames: list) -> tuple[list, dict, TokenBatch]:
    """Encode every recorded frame once (with the attention signal, which some pruners read).
    Returns the history frames and their cache entries (the timed decision encodes the last frame
    itself) and the measured call's pruner input: the current frame and its StreamVLN memory."""
    model.set_pruner(build_pruner("vispruner"))
    model.reset(instruction)
    for f in frames:
        model.frames.add(f)
    current = len(frames) - 1
    memory = history_indices(current, memory_frames(model))
    enc = model.frames.tokens(memory + [current])
    batch = TokenBatch(
        enc.features[-1:],
        attention=enc.attention[-1:],
        history=enc.features[None, :-1],
        history_attention=enc.attention[None, :-1],
    )
    model.frames.tokens(list(range(current)))
    encoded = {i: e for i, e in model.frames.encoded.items() if i != current}
    return list(model.frames.frames[:current]), encoded, batch


def prepare(model, instruction: str, frames: list, history: tuple):
    """Start an episode whose history frames come from the cache; returns the decision to time:
    the new frame through the tower, the pruner, the prefill of a fresh window and the decode."""

    def decide():
        model.reset(instruction)
        model.frames.frames, model.frames.encoded = list(history[0]), dict(history[1])
        model.act(frames[-1])

    return decide


class PhaseClock:
    """Wraps the backend's layer runner: time of its prefill calls (more than one new token) and
    decode calls (one token) since the last `reset` (synchronising first on CUDA)."""

    def __init__(self, model, device: torch.device):
        self.forward, self.cuda = model.runner.forward, device.type == "cuda"
        model.runner.forward = self
        self.reset()

    def reset(self) -> None:
        self.ms = {"prefill": 0.0, "decode": 0.0}

    def __call__(self, embeds, *args, **kwargs):
        if self.cuda:
            torch.cuda.synchronize()
        start = time.perf_counter()
        out = self.forward(embeds, *args, **kwargs)
        if self.cuda:
            torch.cuda.synchronize()
        self.ms["prefill" if embeds.shape[1] > 1 else "decode"] += (time.perf_counter() - start) * 1e3
        return out


def efficiency(cfg: DictConfig) -> list[dict]:
    spec = model_settings(cfg.model)
    name, preset = spec.pop("name"), spec.pop("preset")
    device, dtype = torch.device(spec.pop("device", "cpu")), dtype_of(spec.pop("dtype", "float32"))
    checkpoint = spec.pop("checkpoint", None)
    spec.pop("max_new_tokens", None)
    if checkpoint:  # trained weights (e.g. the zoo agent), on their own architecture
        path = project_path(checkpoint)
        model = backend_class(name).from_pretrained(
            str(path), dtype=dtype, device=str(device), max_new_tokens=cfg.decode_tokens, **spec
        )
    else:
        with device:  # random init directly on the device (the full preset has billions of weights)
            model = backend_class(name).from_preset(preset, seed=cfg.seed, max_new_tokens=cfg.decode_tokens, **spec)
    model = model.to(dtype=dtype)
    phases = PhaseClock(model, device)
    model.stop_ids = set()  # decode exactly `decode_tokens` for every method
    instruction, frames = record_frames(cfg.steps, 224, cfg.frames)
    extra = OmegaConf.to_container(cfg.pruner_args, resolve=True)
    pruners = {}
    for p in cfg.pruners:  # conf/pruner/<name>.yaml settings, under this model's pruner_args
        pruners[p] = build_pruner(p, ratio=cfg.ratio, seed=cfg.seed, **{**pruner_settings(p), **extra.get(p, {})})
    history = encode_history(model, instruction, frames)
    times = {p: {"step": [], "prefill": [], "decode": []} for p in pruners}
    info = {}
    for rep in range(cfg.warmup + cfg.repeats):  # interleaved: A B C A B C ...
        for p, pruner in pruners.items():
            model.set_pruner(pruner)
            phases.reset()
            ms = measure(prepare(model, instruction, frames, history), repeats=1, warmup=0, device=device)
            if rep >= cfg.warmup:
                times[p]["step"].append(ms["median_ms"])
                for phase, value in phases.ms.items():
                    times[p][phase].append(value)
            info[p] = model.last_call
    overhead = pruner_overhead(pruners, history[2], cfg.repeats, model, device)
    counted = model if checkpoint else None  # a preset's shapes are counted on the meta device
    rows = []
    for p, pruner in pruners.items():
        t = sorted(times[p]["step"])
        median = t[len(t) // 2]
        prompt = info[p].prompt_tokens
        vis, frames_in = _visual_tokens(model, info[p], pruner)
        flops = step_flops(name, preset, vis, prompt - vis, pruner, num_frames=frames_in, model=counted)["total"] / 1e12
        rows.append(
            {
                "method": p,
                "ratio": cfg.ratio,
                "latency_ms": median,
                "p90_ms": t[min(len(t) - 1, round(0.9 * (len(t) - 1)))],
                "prefill_ms": sorted(times[p]["prefill"])[len(t) // 2],
                "decode_ms": sorted(times[p]["decode"])[len(t) // 2],
                "fps": 1000.0 / median,
                "tflops": flops,
                "pruner_ms": overhead.get(p),
                "visual_tokens": vis,
                "prompt_tokens": prompt,
            }
        )
    base = next(r for r in rows if r["method"] == "none") if "none" in pruners else None
    for r in rows:
        r["latency_vs_none"] = r["latency_ms"] / base["latency_ms"] if base else None
        r["tflops_vs_none"] = r["tflops"] / base["tflops"] if base and r["tflops"] and base["tflops"] else None
    return rows


def pruner_overhead(pruners: dict, batch: TokenBatch, repeats: int, model, device: torch.device | str = "cpu") -> dict:
    """Median time (ms) of each vision-side pruner's `select` on the measured call's tower
    features; in-LLM pruners run inside the prefill and get None."""
    out = {}
    for p, pruner in pruners.items():
        if p != "none" and not isinstance(pruner, LLMPruner):
            given = pruner_input(model, batch, pruner)
            out[p] = measure(lambda: pruner.select(given), repeats=repeats, warmup=1, device=device)["median_ms"]
    return out


def pruner_input(model, batch: TokenBatch, pruner) -> TokenBatch:
    """`batch` as the backend hands it to `pruner`: StreamVLN's projected tokens where the pruner selects on
    them (`prune_at: post_projector`, `Pruner.projected`), the instruction's LLM embeddings where it reads them."""
    project = isinstance(model, StreamVLN) and (model.prune_at == "post_projector" or pruner.projected)
    if not project and "text" not in pruner.requires:
        return batch
    with torch.no_grad():
        text = None
        if "text" in pruner.requires:
            ids = model.tokenizer(model.instruction, add_special_tokens=False).input_ids
            text = model.llm.get_input_embeddings()(torch.tensor([ids], device=model.device))
        return TokenBatch(
            model.mm_projector(batch.features) if project else batch.features,
            attention=batch.attention,
            history=model.mm_projector(batch.history) if project else batch.history,
            history_attention=batch.history_attention,
            text=text,
            grid=batch.grid,
        )


def _visual_tokens(model, call: CallRecord, pruner) -> tuple[int, int]:
    """Visual tokens entering the LLM in the measured call (the kept ones; every frame's full grid
    for an in-LLM pruner; the pooled grid without pruning) and the number of frames they cover."""
    if call.kept_current is not None:
        return len(call.kept_current) + len(call.kept_history or []), call.num_frames
    return call.num_frames * model.llm_tokens_per_frame(isinstance(pruner, LLMPruner)), call.num_frames


def write_tables(rows: list[dict], out: Path, header: str) -> str:
    out.mkdir(parents=True, exist_ok=True)
    cols = ["method", "ratio", "fps", "tflops", "latency_ms", "p90_ms", "prefill_ms", "decode_ms", "pruner_ms"]
    cols += ["visual_tokens", "prompt_tokens", "latency_vs_none", "tflops_vs_none"]
    fmt = {
        "fps": "{:.2f}",
        "tflops": "{:.3g}",  # 3 significant digits: the embedded agent runs ~5e-4 TFLOPs a step
        "latency_ms": "{:.1f}",
        "p90_ms": "{:.1f}",
        "prefill_ms": "{:.1f}",
        "decode_ms": "{:.1f}",
        "pruner_ms": "{:.1f}",
        "latency_vs_none": "{:.2f}",
        "tflops_vs_none": "{:.2f}",
    }

    def cell(r, c):
        v = r[c]
        return "n/a" if v is None else fmt.get(c, "{}").format(v)

    md = [header, "", *markdown_table(cols, [[cell(r, c) for c in cols] for r in rows])]
    (out / "efficiency.md").write_text("\n".join(md) + "\n")
    with open(out / "efficiency.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows([{c: r[c] for c in cols} for r in rows])
    tex = ["\\begin{tabular}{l" + "r" * (len(cols) - 1) + "}", " & ".join(cols).replace("_", "\\_") + " \\\\ \\hline"]
    tex += [" & ".join(cell(r, c) for c in cols) + " \\\\" for r in rows]
    (out / "efficiency.tex").write_text("\n".join(tex + ["\\end{tabular}"]) + "\n")
    return "\n".join(md)


def main() -> None:
    import hydra

    @hydra.main(config_path=str(ROOT / "conf"), config_name="profile", version_base="1.3")
    def app(cfg: DictConfig) -> None:
        rows = efficiency(cfg)
        ckpt = cfg.model.get("checkpoint")
        source = f"checkpoint={ckpt}" if ckpt else f"preset={cfg.model.preset}"
        header = (
            f"{cfg.model.name} {source} ratio={cfg.ratio} repeats={cfg.repeats} "
            f"decode_tokens={cfg.decode_tokens} frames={cfg.frames} device={cfg.model.device} "
            f"dtype={cfg.model.dtype} | torch {torch.__version__}, {platform.machine()}, "
            f"{torch.get_num_threads()} threads"
        )
        print(
            write_tables(rows, ROOT / cfg.out_dir if not Path(cfg.out_dir).is_absolute() else Path(cfg.out_dir), header)
        )

    app()


if __name__ == "__main__":
    main()

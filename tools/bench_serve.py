"""Serving benchmark: `/step` over loopback HTTP vs `StreamingAgent.step` called directly, per
pruner, on the same frames in one run (passes interleaved), printed as a Markdown table.

    python tools/bench_serve.py                                   # none vs ours at 0.9, tiny StreamVLN
    python tools/bench_serve.py --pruners none ours divprune --requests 60 --frames synthetic

Sessions run in `chunk` mode, so every request is one model call (plus the queued actions it
returns); a session that stops is replaced by a new one and the frame stream goes on. Frames are
PNG-encoded before timing. HTTP overhead = round trip minus the agent time the server reports
(transport, routing, PNG decode, JSON; "in handler": body read, decode and thread hand-off
inside the server's handler); "/step - direct" pairs each request with the same request made
directly (same frames, same actions).
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

from robot_client import encode  # noqa: E402
from serve import ServerThread, build_app  # noqa: E402

from eval.streaming import StreamingAgent  # noqa: E402

INSTRUCTION = "Walk out of the bedroom into the hallway and stop next to the red box."


def record_frames(n: int, source: str, size: int) -> list[np.ndarray]:
    """`n` frames: the MiniWorld expert's views of episode 0 (repeated episodes as needed) or noise."""
    if source == "synthetic":
        rng = np.random.default_rng(0)
        return [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(n)]
    from eval.envs.miniworld import MiniWorldVLN, load_miniworld

    env, out = MiniWorldVLN(image_size=size), []
    episodes = load_miniworld("val_unseen", 4)
    while len(out) < n:
        out.append(env.reset(episodes[len(out) % len(episodes)]))
        while not env.done and len(out) < n:
            out.append(env.step(env.expert_action()))
    return out


def config(pruner: str, ratio: float, seed: int):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="serve", overrides=[f"pruner={pruner}", f"ratio={ratio}", f"seed={seed}"])


def direct_pass(backend, frames: list[np.ndarray]) -> np.ndarray:
    """Milliseconds of each `StreamingAgent.step`, a new session after each STOP."""
    agent, out = None, []
    for rgb in frames:
        if agent is None or agent.done:
            agent = StreamingAgent(backend, INSTRUCTION, "chunk")
        start = time.perf_counter()
        agent.step(rgb)
        out.append((time.perf_counter() - start) * 1e3)
    return np.array(out)


def http_pass(client: httpx.Client, bodies: list[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Round-trip, server-handler and agent milliseconds of each `/step`, and the pass's wall seconds."""
    sid, done, rtt, server_ms, agent_ms = None, True, [], [], []
    wall = time.perf_counter()
    for body in bodies:
        if done:
            if sid is not None:
                client.delete(f"/sessions/{sid}")
            sid = client.post("/sessions", json={"instruction": INSTRUCTION, "mode": "chunk"}).json()["session_id"]
        start = time.perf_counter()
        r = client.post(f"/sessions/{sid}/step", content=body, headers={"content-type": "image/png"})
        rtt.append((time.perf_counter() - start) * 1e3)
        res = r.json()
        agent_ms.append(res["latency_ms"])
        server_ms.append(res["server_ms"])
        done = res["done"]
    wall = time.perf_counter() - wall
    client.delete(f"/sessions/{sid}")
    return np.array(rtt), np.array(server_ms), np.array(agent_ms), wall


def bench(pruner: str, args, frames: list[np.ndarray], bodies: list[bytes]) -> dict:
    cfg = config(pruner, args.ratio, args.seed)
    app, _ = build_app(cfg)
    backend = app.state.sessions.backend
    direct, rtt, server_ms, agent_ms, walls = [], [], [], [], []
    with ServerThread(app) as url, httpx.Client(base_url=url, timeout=120) as client:
        http_pass(client, bodies[: args.warmup])
        direct_pass(backend, frames[: args.warmup])
        for _ in range(args.repeats):
            direct.append(direct_pass(backend, frames))
            r, s, a, w = http_pass(client, bodies)
            rtt.append(r)
            server_ms.append(s)
            agent_ms.append(a)
            walls.append(w)
    direct, rtt, agent_ms = np.concatenate(direct), np.concatenate(rtt), np.concatenate(agent_ms)
    server_ms = np.concatenate(server_ms)
    return {
        "pruner": pruner if pruner == "none" else f"{pruner} r{args.ratio}",
        "req_s": len(rtt) / sum(walls),
        "rtt_p50": np.percentile(rtt, 50),
        "rtt_p90": np.percentile(rtt, 90),
        "direct_p50": np.percentile(direct, 50),
        "direct_p90": np.percentile(direct, 90),
        "overhead_p50": np.percentile(rtt - agent_ms, 50),
        "overhead_p90": np.percentile(rtt - agent_ms, 90),
        "handler_p50": np.percentile(server_ms - agent_ms, 50),
        "vs_direct_p50": np.percentile(rtt - direct, 50),
    }


COLUMNS = [
    ("pruner", "method", "{}"),
    ("req_s", "HTTP req/s", "{:.1f}"),
    ("rtt_p50", "/step p50 ms", "{:.1f}"),
    ("rtt_p90", "/step p90 ms", "{:.1f}"),
    ("direct_p50", "direct p50 ms", "{:.1f}"),
    ("direct_p90", "direct p90 ms", "{:.1f}"),
    ("overhead_p50", "HTTP overhead p50 ms", "{:.2f}"),
    ("overhead_p90", "HTTP overhead p90 ms", "{:.2f}"),
    ("handler_p50", "of which in handler p50 ms", "{:.2f}"),
    ("vs_direct_p50", "/step - direct p50 ms", "{:.2f}"),
]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pruners", nargs="+", default=["none", "ours"])
    p.add_argument("--ratio", type=float, default=0.9)
    p.add_argument(
        "--seed", type=int, default=7, help="model seed (7: the tiny random model moves instead of stopping)"
    )
    p.add_argument("--requests", type=int, default=40, help="/step requests per pass")
    p.add_argument("--repeats", type=int, default=3, help="interleaved direct / HTTP passes per method")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--frames", choices=["miniworld", "synthetic"], default="miniworld")
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    frames = record_frames(args.requests, args.frames, args.image_size)
    bodies = [encode(f)[0] for f in frames]
    rows = [bench(name, args, frames, bodies) for name in args.pruners]
    print(
        f"tiny StreamVLN, chunk mode, {args.requests} requests x {args.repeats} passes, {args.frames} frames "
        f"{args.image_size}x{args.image_size} PNG ({np.mean([len(b) for b in bodies]) / 1024:.0f} KiB), "
        f"torch {torch.__version__} with {args.threads} thread(s), {platform.processor() or platform.machine()}\n"
    )
    print("| " + " | ".join(c[1] for c in COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for row in rows:
        print("| " + " | ".join(fmt.format(row[key]) for key, _, fmt in COLUMNS) + " |")


if __name__ == "__main__":
    main()

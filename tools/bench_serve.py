"""Serving benchmark: `/step` over loopback HTTP vs `StreamingAgent.step` called directly, per
pruner, on the same frames in one run (passes interleaved), printed as a Markdown table.

    python tools/bench_serve.py                                   # none vs ours at 0.9, tiny StreamVLN
    python tools/bench_serve.py --pruners none ours divprune --requests 60 --frames synthetic

Sessions run in `chunk` mode, so every request is one model call (plus the queued actions it
returns); a session that stops is replaced by a new one and the frame stream goes on. Frames are
encoded (PNG, or JPEG with `--format jpeg`) before timing; the direct calls get the decoded pixels.
Each frame goes directly and over HTTP back to back, so both see the same machine load, and their
actions must agree. req/s: one sequential client, 1000 / mean ms. HTTP overhead: round trip minus
the agent time the server reports (transport, routing, image decode, JSON); "in handler": the part
inside the server's handler (body read, decode, thread hand-off); "/step - direct": each request
minus the same request made directly. The server runs in its own process, as deployed
(`--in-process`: on a thread of this one), seeded like the direct backend, so both hold the same weights.
The client keeps one connection open: the standard library's `http.client` (`--client stdlib`, the
least client-side work) or `httpx` (`--client httpx`, as `tools/robot_client.py`).
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import platform
import secrets
import socket
import subprocess
import sys
import time
from contextlib import contextmanager

import httpx
import numpy as np
import torch

from eval.analysis.markdown import markdown_table
from eval.paths import ROOT
from eval.serving.agent import StreamingAgent
from eval.serving.app import ServerThread, build_app, build_backend, rgb_image
from eval.serving.client import encode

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


def overrides(pruner: str, args) -> list[str]:
    """The `conf/serve.yaml` overrides of one benchmarked server (and of its direct twin)."""
    return [
        "model.checkpoint=null",
        f"pruner={pruner}",
        f"ratio={args.ratio}",
        f"seed={args.seed}",
        f"serve.model_thread={not args.inline}",
    ]


def config(overrides: list[str]):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="serve", overrides=overrides)


class Client:
    """One keep-alive connection to the server: `request(method, path, body, content_type) -> JSON`."""

    def __init__(self, url: str, kind: str, token: str):
        if kind not in ("stdlib", "httpx"):
            raise ValueError(f"client must be 'stdlib' or 'httpx', got {kind!r}")
        self.kind, self.auth = kind, {"Authorization": f"Bearer {token}"}
        if kind == "httpx":
            self.conn = httpx.Client(base_url=url, timeout=120)
        else:
            host, port = url.removeprefix("http://").rsplit(":", 1)
            self.conn = http.client.HTTPConnection(host, int(port), timeout=120)

    def request(self, method: str, path: str, body: bytes | dict | None = None, content_type: str = "") -> dict:
        if isinstance(body, dict):
            body, content_type = json.dumps(body).encode(), "application/json"
        headers = {**self.auth, **({"content-type": content_type} if content_type else {})}
        if self.kind == "httpx":
            resp = self.conn.request(method, path, content=body, headers=headers)
            status, data = resp.status_code, resp.content
        else:
            self.conn.request(method, path, body=body, headers=headers)
            resp = self.conn.getresponse()
            status, data = resp.status, resp.read()
        if status >= 400:
            raise RuntimeError(f"{method} {path}: HTTP {status}: {data[:200]!r}")
        return json.loads(data)

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.conn.close()


def lockstep_pass(backend, client: Client, frames: list[np.ndarray], bodies: list[bytes], flip: int):
    """Each frame once through `StreamingAgent.step` and once through `/step`, back to back (which
    goes first alternates), both sessions in lockstep and renewed after each STOP. Rows: direct ms,
    round-trip ms, server-handler ms, server-agent ms."""
    kind = "image/jpeg" if bodies[0][:2] == b"\xff\xd8" else "image/png"
    agent, sid, rows = None, None, []
    for i, (rgb, body) in enumerate(zip(frames, bodies)):
        if agent is None or agent.done:
            agent = StreamingAgent(backend, INSTRUCTION, "chunk")
            if sid is not None:
                client.request("DELETE", f"/sessions/{sid}")
            sid = client.request("POST", "/sessions", {"instruction": INSTRUCTION, "mode": "chunk"})["session_id"]
        for first in (True, False):
            if first == bool((i + flip) % 2):
                start = time.perf_counter()
                direct = agent.step(rgb)
                direct_ms = (time.perf_counter() - start) * 1e3
            else:
                start = time.perf_counter()
                res = client.request("POST", f"/sessions/{sid}/step", body, kind)
                rtt = (time.perf_counter() - start) * 1e3
        if res["actions"] != direct.actions:
            raise RuntimeError(f"request {i}: /step gave {res['actions']}, StreamingAgent.step {direct.actions}")
        rows.append((direct_ms, rtt, res["server_ms"], res["latency_ms"]))
    client.request("DELETE", f"/sessions/{sid}")
    return np.array(rows)


@contextmanager
def server_process(overrides: list[str], threads: int, token: str):
    """`python tools/serve.py <overrides>` in its own process (as deployed) on a free loopback port, with
    `eval.threads=threads` and `STPRUNE_TOKEN=token`; yields its URL once /health answers."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cmd = [
        sys.executable,
        str(ROOT / "tools" / "serve.py"),
        *overrides,
        f"serve.port={port}",
        "serve.log_level=warning",
        f"eval.threads={threads}",
    ]
    env = {**os.environ, "STPRUNE_TOKEN": token}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL)
    url, deadline = f"http://127.0.0.1:{port}", time.monotonic() + 120
    try:
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"{' '.join(cmd)} exited with {proc.returncode}")
            try:
                httpx.get(f"{url}/health", timeout=1).raise_for_status()
                break
            except httpx.HTTPError:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the server did not answer on {url} within 120 s") from None
                time.sleep(0.2)
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def bench(pruner: str, args, frames: list[np.ndarray], bodies: list[bytes]) -> dict:
    cfg = config(overrides(pruner, args))
    if args.in_process:
        app, _ = build_app(cfg)
        backend, server, token = app.state.sessions.backend, ServerThread(app), app.state.token
    else:
        token = secrets.token_urlsafe(24)
        backend, server = build_backend(cfg), server_process(overrides(pruner, args), args.threads, token)
    with server as url, Client(url, args.client, token) as client:
        lockstep_pass(backend, client, frames[: args.warmup], bodies[: args.warmup], 0)
        rows = np.concatenate([lockstep_pass(backend, client, frames, bodies, r) for r in range(args.repeats)])
    direct, rtt, server_ms, agent_ms = rows.T
    return {
        "pruner": pruner if pruner == "none" else f"{pruner} r{args.ratio}",
        "req_s": 1e3 / rtt.mean(),
        "direct_s": 1e3 / direct.mean(),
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
    ("req_s", "/step req/s", "{:.1f}"),
    ("direct_s", "direct steps/s", "{:.1f}"),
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
    p.add_argument("--format", choices=["png", "jpeg"], default="png", help="frame encoding on the wire")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--client", choices=["stdlib", "httpx"], default="stdlib", help="the benchmark's HTTP client")
    p.add_argument("--inline", action="store_true", help="serve.model_thread=false: steps run on the event loop")
    p.add_argument(
        "--in-process", action="store_true", help="server on a thread of this process (default: its own process)"
    )
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    frames = record_frames(args.requests, args.frames, args.image_size)
    bodies = [encode(f, args.format)[0] for f in frames]
    frames = [rgb_image(b) for b in bodies]  # the pixels the server sees (JPEG is lossy)
    rows = [bench(name, args, frames, bodies) for name in args.pruners]
    kib = np.mean([len(b) for b in bodies]) / 1024
    print(
        f"tiny StreamVLN, chunk mode, {args.requests} requests x {args.repeats} passes, {args.frames} frames "
        f"{args.image_size}x{args.image_size} {args.format.upper()} ({kib:.0f} KiB), "
        f"server {'thread in the client process' if args.in_process else 'in its own process'}, "
        f"steps {'inline on the event loop' if args.inline else 'on a worker thread'}, {args.client} client, "
        f"torch {torch.__version__} with {args.threads} thread(s), {platform.processor() or platform.machine()}\n"
    )
    cells = [[fmt.format(row[key]) for key, _, fmt in COLUMNS] for row in rows]
    print("\n".join(markdown_table([c[1] for c in COLUMNS], cells)))


if __name__ == "__main__":
    main()

"""Robot deployment server: one model, many navigation sessions over HTTP (FastAPI + uvicorn).

The command line is `tools/serve.py`.

The config is `conf/serve.yaml`: every group and key of `eval/run.py`'s `conf/config.yaml` plus `serve`.

    POST   /sessions              {"instruction": "...", "mode": "chunk" | "step"} -> {"session_id", ...}
    POST   /sessions/{id}/step    PNG / JPEG bytes (Content-Type image/png, image/jpeg or
                                  application/octet-stream) or JSON {"image": base64, "depth": base64
                                  PNG, "pose": 4 x 4} -> {"actions", "action_names", "latency_ms", ...}
    DELETE /sessions/{id}
    GET    /health                {"status": "ok"}; with the token also model, pruner, ratio, device, sessions

Only the operator's clients can drive the robot (as Jupyter and other local servers guard themselves): every
request needs `Authorization: Bearer <token>` (`serve.token`, else `STPRUNE_TOKEN`, else a random one per
start, printed once; compared in constant time) except the bare liveness `GET /health`; a Host header other
than loopback, the bind address or `serve.allowed_hosts` gets 403 (DNS rebinding), and so does any browser
`Origin` not in `serve.allowed_origins` (none by default; no CORS headers are ever sent).

Actions are VLN-CE ids (0 STOP, 1 FORWARD 0.25 m, 2 LEFT 15 deg, 3 RIGHT 15 deg). All sessions share
the model; its use is serialised by one lock and each session swaps its own episode state in
(`eval.serving.agent`). Bad requests get a 4xx with a one-line `detail`; idle sessions are freed.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import io
import json
import logging
import secrets
import threading
import time
import traceback
from contextlib import asynccontextmanager
from dataclasses import dataclass

import numpy as np
import torch
import uvicorn
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from omegaconf import DictConfig, OmegaConf
from starlette.concurrency import run_in_threadpool

from eval.serving.agent import MAX_SIDE, MODES, FrameError, StreamingAgent

log = logging.getLogger("stprune.serve")
MIN_TOKEN = 16
LOOPBACK = ("127.0.0.1", "localhost", "::1")
WILDCARD = ("0.0.0.0", "::", "")
RAW_TYPES = ("image/png", "image/jpeg", "image/jpg", "application/octet-stream")


@dataclass
class ServeOptions:
    """The `serve` block of conf/serve.yaml."""

    host: str = "127.0.0.1"
    port: int = 8000
    mode: str = "chunk"
    idle_timeout_s: float = 300.0
    max_sessions: int = 16
    max_steps: int = 500
    max_body_mb: float = 16.0
    max_instruction_chars: int = 10_000
    image_size: tuple[int, int] | None = None
    model_thread: bool = True
    log_level: str = "info"
    token: str | None = None  # None: a random one per start (`create_app`)
    allowed_hosts: tuple[str, ...] = ()
    allowed_origins: tuple[str, ...] = ()

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"serve.mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not 0 <= int(self.port) <= 65535:
            raise ValueError(f"serve.port must lie in [0, 65535], got {self.port}")
        for name in ("idle_timeout_s", "max_sessions", "max_steps", "max_body_mb", "max_instruction_chars"):
            if not getattr(self, name) > 0:
                raise ValueError(f"serve.{name} must be > 0, got {getattr(self, name)}")
        if self.image_size is not None:
            size = tuple(int(s) for s in self.image_size)
            if len(size) != 2 or not all(1 <= s <= MAX_SIDE for s in size):
                raise ValueError(f"serve.image_size must be null or [H, W] in [1, {MAX_SIDE}], got {self.image_size}")
            self.image_size = size
        token = self.token
        if token is not None and not (
            isinstance(token, str) and len(token) >= MIN_TOKEN and token.isascii() and token.isprintable()
            and " " not in token
        ):  # fmt: skip
            raise ValueError(
                f"serve.token (or STPRUNE_TOKEN) must be at least {MIN_TOKEN} printable ASCII characters without "
                f"spaces, or null for a random one"
            )
        for name in ("allowed_hosts", "allowed_origins"):
            values = getattr(self, name)
            if isinstance(values, str) or not all(isinstance(v, str) and v for v in values):
                raise ValueError(f"serve.{name} must be a list of non-empty strings, got {values!r}")
            setattr(self, name, tuple(v.lower().rstrip("/") for v in values))


class HTTPError(Exception):
    """A request the server refuses: status code and a one-line reason."""

    def __init__(self, status: int, detail: str):
        super().__init__(detail)
        self.status, self.detail = status, detail


def open_image(data: bytes, what: str = "image"):
    """PNG or JPEG bytes -> a decoded PIL image; refuses other formats, empty, broken or huge ones."""
    from PIL import Image, UnidentifiedImageError

    if not data:
        raise HTTPError(400, f"{what}: empty body; send PNG or JPEG bytes")
    try:
        img = Image.open(io.BytesIO(data))
    except UnidentifiedImageError:
        raise HTTPError(400, f"{what}: body is not a PNG or JPEG image ({len(data)} bytes)") from None
    if img.format not in ("PNG", "JPEG"):
        raise HTTPError(415, f"{what}: {img.format} images are not accepted; send PNG or JPEG")
    w, h = img.size
    if not (1 <= h <= MAX_SIDE and 1 <= w <= MAX_SIDE):
        raise HTTPError(422, f"{what}: height and width must lie in [1, {MAX_SIDE}], got {h} x {w}")
    try:
        img.load()
    except (OSError, ValueError) as err:
        raise HTTPError(400, f"{what}: cannot decode the {img.format} data ({err})") from None
    return img


def rgb_image(data: bytes) -> np.ndarray:
    """A uint8 `(H, W, 3)` frame from PNG / JPEG bytes (other channel counts are refused)."""
    img = open_image(data)
    if img.mode != "RGB":
        bands = len(img.getbands())
        raise HTTPError(422, f"image: mode {img.mode} has {bands} channel(s); send a 3-channel RGB image")
    return np.asarray(img)


def b64(value, field: str) -> bytes:
    if not isinstance(value, str):
        raise HTTPError(422, f"{field} must be a base64 string, got {type(value).__name__}")
    if value.startswith("data:") and "," in value:  # data URL
        value = value.split(",", 1)[1]
    try:
        return base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError):
        raise HTTPError(400, f"{field} is not valid base64 ({len(value)} characters)") from None


def parse_step(content_type: str, body: bytes) -> tuple[np.ndarray, np.ndarray | None, object]:
    """The step body -> (rgb, depth, pose)."""
    kind = content_type.split(";")[0].strip().lower()
    if kind in RAW_TYPES or kind == "":
        return rgb_image(body), None, None
    if kind != "application/json":
        raise HTTPError(415, f"Content-Type {kind!r} not accepted; use image/png, image/jpeg or application/json")
    data = json_object(body, '{"image": "<base64 PNG or JPEG>"}')
    if "image" not in data:
        raise HTTPError(422, 'image: missing; send {"image": "<base64 PNG or JPEG>"}')
    rgb = rgb_image(b64(data["image"], "image"))
    depth = None if data.get("depth") is None else np.asarray(open_image(b64(data["depth"], "depth"), "depth"))
    return rgb, depth, data.get("pose")


def json_object(body: bytes, example: str) -> dict:
    try:
        data = json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise HTTPError(400, f"body must be a JSON object {example}") from None
    if not isinstance(data, dict):
        raise HTTPError(400, f"body must be a JSON object {example}, got a JSON {type(data).__name__}")
    return data


def host_name(header: str) -> str:
    """The name in a Host header, without the port (`[::1]:8000` -> `::1`), lower case."""
    header = header.strip().lower()
    if header.startswith("["):
        return header[1 : header.find("]")] if "]" in header else header
    return header.rsplit(":", 1)[0] if header.count(":") == 1 else header


def authorized(headers, token: bytes) -> bool:
    """Whether the `Authorization: Bearer <token>` header of `headers` carries `token` (constant-time comparison)."""
    scheme, _, given = headers.get("authorization", "").partition(" ")
    return scheme.lower() == "bearer" and secrets.compare_digest(given.strip().encode("latin-1"), token)


class Guard:
    """ASGI middleware in front of the app: the Host allow-list (none when bound to a wildcard address and no
    `allowed_hosts` are named: the network then reaches it under any name), no browser Origin but the allowed
    ones, and the bearer token on every request but the bare liveness `GET /health`. A refused request never
    reaches the app, so it changes no session."""

    def __init__(self, app, token: str, options: ServeOptions):
        self.app, self.token = app, token.encode()
        names = set(LOOPBACK) | set(options.allowed_hosts) | {options.host.lower()}
        self.hosts = None if options.host in WILDCARD and not options.allowed_hosts else names
        self.origins = set(options.allowed_origins)

    def refusal(self, scope) -> tuple[int, str] | None:
        headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope["headers"]}
        host = host_name(headers.get("host", ""))
        if self.hosts is not None and host not in self.hosts:
            return 403, f"Host {host!r} is not allowed (serve.allowed_hosts; loopback and serve.host always are)"
        origin = headers.get("origin")
        if origin is not None and origin.lower().rstrip("/") not in self.origins:
            return 403, f"cross-origin requests are refused (Origin {origin!r:.80}; serve.allowed_origins)"
        if not authorized(headers, self.token) and not (scope["method"] == "GET" and scope["path"] == "/health"):
            return 401, "missing or wrong token: send Authorization: Bearer <token> (printed by tools/serve.py)"
        return None

    async def __call__(self, scope, receive, send):
        refused = self.refusal(scope) if scope["type"] == "http" else None
        if refused is None:
            return await self.app(scope, receive, send)
        status, detail = refused
        extra = {"WWW-Authenticate": "Bearer"} if status == 401 else {}
        await JSONResponse({"detail": detail}, status_code=status, headers=extra)(scope, receive, send)


class Session:
    def __init__(self, agent: StreamingAgent):
        self.agent, self.last_used, self.busy = agent, time.monotonic(), 0


class Sessions:
    """The live sessions; a session idle (not stepping) for `idle_timeout_s` is freed."""

    def __init__(self, backend, options: ServeOptions):
        self.backend, self.options = backend, options
        self.items: dict[str, Session] = {}
        self.lock = threading.Lock()

    def expire(self) -> list[str]:
        limit = time.monotonic() - self.options.idle_timeout_s
        with self.lock:
            old = [k for k, s in self.items.items() if s is not None and not s.busy and s.last_used < limit]
            for k in old:
                del self.items[k]
        for k in old:
            log.info("session %s freed after %.0f s idle", k, self.options.idle_timeout_s)
        return old

    def create(self, instruction: str, mode: str) -> str:
        self.expire()
        with self.lock:
            if len(self.items) >= self.options.max_sessions:
                raise HTTPError(
                    429,
                    f"server holds max_sessions={self.options.max_sessions} sessions; DELETE one or wait "
                    f"{self.options.idle_timeout_s:g} s for idle ones to be freed",
                )
            sid = secrets.token_hex(8)
            self.items[sid] = None  # reserved while the agent is built
        try:
            agent = StreamingAgent(self.backend, instruction, mode, self.options.max_steps, self.options.image_size)
        except BaseException:
            with self.lock:
                del self.items[sid]
            raise
        with self.lock:
            self.items[sid] = Session(agent)
        return sid

    def get(self, sid: str) -> Session:
        self.expire()
        with self.lock:
            session = self.items.get(sid)
            if session is None:
                raise HTTPError(404, f"unknown session {sid!r} (never created, deleted or freed after idling)")
            session.busy += 1
            session.last_used = time.monotonic()
        return session

    def release(self, session: Session) -> None:
        with self.lock:
            session.busy -= 1
            session.last_used = time.monotonic()

    def delete(self, sid: str) -> bool:
        with self.lock:
            return self.items.pop(sid, None) is not None

    def __len__(self) -> int:
        with self.lock:
            return len(self.items)


def create_app(backend, options: ServeOptions, info: dict | None = None):
    """The FastAPI app serving `backend` (one model for all sessions) behind `Guard`; `info` goes into /health
    (for holders of the token, `app.state.token`: `options.token`, or a random one)."""
    sessions = Sessions(backend, options)
    token = options.token or secrets.token_urlsafe(32)
    started = time.monotonic()
    max_body = int(options.max_body_mb * 2**20)

    @asynccontextmanager
    async def lifespan(app):
        async def reap():
            while True:
                await asyncio.sleep(min(5.0, options.idle_timeout_s / 4))
                sessions.expire()

        task = asyncio.create_task(reap())
        yield
        task.cancel()

    app = FastAPI(title="stprune navigation server", lifespan=lifespan)
    app.state.sessions, app.state.token = sessions, token
    app.add_middleware(Guard, token=token, options=options)

    @app.exception_handler(HTTPError)
    async def refused(request: Request, err: HTTPError):
        return JSONResponse({"detail": err.detail}, status_code=err.status)

    async def read_body(request: Request) -> bytes:
        length = request.headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > max_body:
            raise HTTPError(413, f"body of {int(length)} bytes exceeds serve.max_body_mb={options.max_body_mb:g}")
        chunks, size = [], 0
        async for chunk in request.stream():
            size += len(chunk)
            if size > max_body:
                raise HTTPError(413, f"body of over {max_body} bytes exceeds serve.max_body_mb={options.max_body_mb:g}")
            chunks.append(chunk)
        return b"".join(chunks)

    @app.get("/health")
    async def health(request: Request):
        if not authorized(request.headers, token.encode()):
            return {"status": "ok"}  # liveness only: the details need the token
        return {
            "status": "ok",
            **(info or {}),
            "device": str(backend.device),
            "threads": torch.get_num_threads(),
            "mode": options.mode,
            "sessions": len(sessions),
            "uptime_s": round(time.monotonic() - started, 1),
        }

    @app.post("/sessions", status_code=201)
    async def create_session(request: Request):
        data = json_object(await read_body(request), '{"instruction": "<text>"}')
        instruction, mode = data.get("instruction"), data.get("mode", options.mode)
        if instruction is None:
            raise HTTPError(422, 'instruction: missing; send {"instruction": "<text>"}')
        if not isinstance(instruction, str) or not instruction.strip():
            raise HTTPError(422, f"instruction must be a non-empty string, got {instruction!r:.80}")
        if len(instruction) > options.max_instruction_chars:
            raise HTTPError(
                422,
                f"instruction has {len(instruction)} characters; serve.max_instruction_chars is {options.max_instruction_chars}",
            )
        try:
            backend.check_instruction(instruction)
        except ValueError as err:
            raise HTTPError(422, str(err)) from None
        if mode not in MODES:
            raise HTTPError(422, f"mode must be one of {', '.join(MODES)}, got {mode!r:.40}")
        sid = await run_in_threadpool(sessions.create, instruction, mode)
        return {
            "session_id": sid,
            "mode": mode,
            "max_steps": options.max_steps,
            "idle_timeout_s": options.idle_timeout_s,
        }

    @app.post("/sessions/{sid}/step")
    async def step(sid: str, request: Request):
        start = time.perf_counter()
        session = sessions.get(sid)
        try:
            body = await read_body(request)
            args = (sid, session, request.headers.get("content-type", ""), body)
            result = await run_in_threadpool(run_step, *args) if options.model_thread else run_step(*args)
        finally:
            sessions.release(session)
        return JSONResponse({**result, "server_ms": (time.perf_counter() - start) * 1e3})

    def run_step(sid: str, session: Session, content_type: str, body: bytes) -> dict:
        agent = session.agent
        if agent.done:
            raise HTTPError(
                409, f"session {sid} is over after {agent.steps} steps (STOP or max_steps); create a new one"
            )
        rgb, depth, pose = parse_step(content_type, body)
        try:
            return agent.step(rgb, depth, pose).to_dict()
        except FrameError as err:
            raise HTTPError(422, str(err)) from None
        except Exception as err:
            log.error("session %s failed:\n%s", sid, traceback.format_exc())
            sessions.delete(sid)  # its episode state may be half-updated
            raise HTTPError(500, f"internal error ({type(err).__name__}: {err}); session {sid} was closed") from None

    @app.delete("/sessions/{sid}")
    async def delete_session(sid: str):
        if not sessions.delete(sid):
            raise HTTPError(404, f"unknown session {sid!r} (never created, deleted or freed after idling)")
        return {"deleted": sid}

    return app


def describe(cfg: DictConfig) -> dict:
    """The /health fields of a config."""
    return {
        "model": cfg.model.name,
        "preset": None if cfg.model.checkpoint else cfg.model.preset,
        "checkpoint": cfg.model.checkpoint,
        "pruner": cfg.pruner.name,
        "ratio": cfg.ratio,
        "keep": cfg.keep,
    }


def build_backend(cfg: DictConfig):
    """The model of a composed config, seeded as `eval/run.py` seeds it (same seed, same weights)."""
    from eval.loop import build_agent

    torch.manual_seed(cfg.seed)
    return build_agent(cfg)


def build_app(cfg: DictConfig):
    """Model and app from a composed `conf/serve.yaml` config; returns (app, options)."""
    options = ServeOptions(**OmegaConf.to_container(cfg.serve, resolve=True))
    return create_app(build_backend(cfg), options, describe(cfg)), options


class ServerThread:
    """`with ServerThread(app) as url:` runs `app` with uvicorn on a background thread (port 0:
    an ephemeral one) and stops it on exit."""

    def __init__(self, app, host: str = "127.0.0.1", port: int = 0, log_level: str = "warning"):
        self.host = host
        self.server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level=log_level))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> str:
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"uvicorn did not start on {self.host}")
            time.sleep(0.01)
        port = self.server.servers[0].sockets[0].getsockname()[1]
        return f"http://{self.host}:{port}"

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)

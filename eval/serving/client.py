"""Reference robot client for tools/serve.py: streams frames, executes the returned actions on the
caller's (motor) thread while an inference thread has the next request in flight, and prints the
latency of every request.

The command line is `tools/robot_client.py`.

Two threads, as the paper's onboard setting: the inference thread sends a frame and queues the chunk
of actions it gets back; the motor thread executes them (`--action-s` seconds each) and, when
`--prefetch` actions of the chunk are left, hands over the newest frame so the next request runs
while those actions execute. `--prefetch 0` waits for the chunk to finish; with `mode=step` that is
the simulator loop of `eval/run.py`, action for action.
"""

from __future__ import annotations

import io
import queue
import threading
import time
from pathlib import Path

import httpx
import numpy as np

SYMBOLS = "S↑←→"  # STOP, FORWARD, LEFT, RIGHT
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def encode(rgb: np.ndarray, fmt: str = "png", quality: int = 90) -> tuple[bytes, str]:
    """An RGB frame as PNG (lossless) or JPEG bytes and its Content-Type."""
    from PIL import Image

    if fmt not in ("png", "jpeg"):
        raise ValueError(f"fmt must be 'png' or 'jpeg', got {fmt!r}")
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format=fmt.upper(), **({"quality": quality} if fmt == "jpeg" else {}))
    return buf.getvalue(), f"image/{fmt}"


class FolderRobot:
    """A recorded camera stream: each `observe()` gives the next image of the folder (name order),
    None once they run out; actions are only logged."""

    def __init__(self, folder: str | Path):
        self.paths = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.paths:
            raise FileNotFoundError(f"no {'/'.join(IMAGE_SUFFIXES)} images in {folder}")
        self.next, self.executed, self.done = 0, [], False

    def observe(self) -> np.ndarray | None:
        from PIL import Image

        if self.next >= len(self.paths):
            return None
        with Image.open(self.paths[self.next]) as img:
            rgb = np.asarray(img.convert("RGB"))
        self.next += 1
        return rgb

    def execute(self, action: int) -> None:
        self.executed.append(action)


class EnvRobot:
    """An episode of an embedded environment (`eval.envs`): actions move the agent; done when the
    episode is over."""

    def __init__(self, env, episode):
        self.env, self.episode = env, episode
        self.obs = env.reset(episode)
        self.positions = [env.position.copy()]

    @property
    def done(self) -> bool:
        return self.env.done

    def observe(self) -> np.ndarray:
        return self.obs

    def execute(self, action: int) -> None:
        self.obs = self.env.step(action)
        self.positions.append(self.env.position.copy())

    def metrics(self) -> dict:
        from eval.metrics import episode_metrics

        ep = self.episode
        return episode_metrics(
            np.stack(self.positions),
            ep.dense_reference,
            ep.goal,
            self.env.stop_called,
            self.env.success_distance,
            distance_to_goal=getattr(self.env, "geodesic", None),
        )


def reason(resp: httpx.Response) -> str:
    """The server's one-line `detail`, or the body of a response without one."""
    try:
        return str(resp.json()["detail"])
    except (ValueError, KeyError, TypeError):
        return resp.text[:200]


def drive(
    url: str,
    instruction: str,
    robot,
    mode: str | None = None,
    prefetch: int = 1,
    action_s: float = 0.0,
    fmt: str = "png",
    max_requests: int = 1000,
    timeout_s: float = 60.0,
    echo=print,
    token: str | None = None,
) -> dict:
    """Run one session (`token`: the server's, sent as `Authorization: Bearer`): returns the executed actions
    and the per-request responses (with `rtt_ms`)."""
    if prefetch < 0 or action_s < 0 or max_requests < 1:
        raise ValueError(
            f"prefetch and action_s must be >= 0, max_requests >= 1; got {prefetch}, {action_s}, {max_requests}"
        )
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    client = httpx.Client(base_url=url, timeout=timeout_s, headers=headers)
    body = {"instruction": instruction, **({"mode": mode} if mode else {})}
    r = client.post("/sessions", json=body)
    if r.status_code != 201:
        raise RuntimeError(f"POST /sessions: HTTP {r.status_code}: {reason(r)}")
    sid = r.json()["session_id"]
    frames: queue.Queue = queue.Queue(maxsize=1)  # motor -> inference: a frame to plan from, None: stop
    chunks: queue.Queue = queue.Queue()  # inference -> motor: a response, or the error that ended the run
    responses: list[dict] = []

    def infer() -> None:
        try:
            while (frame := frames.get()) is not None:
                data, kind = encode(frame, fmt)
                start = time.perf_counter()
                resp = client.post(f"/sessions/{sid}/step", content=data, headers={"content-type": kind})
                rtt = (time.perf_counter() - start) * 1e3
                if resp.status_code != 200:
                    raise RuntimeError(f"request {len(responses) + 1}: HTTP {resp.status_code}: {reason(resp)}")
                res = {**resp.json(), "rtt_ms": rtt}
                responses.append(res)
                kept = "-" if res["kept_current"] is None else res["kept_current"]
                echo(
                    f"request {len(responses):4d}  rtt {rtt:7.1f} ms  model {res['latency_ms']:7.1f} ms  "
                    f"kept {kept}  actions {''.join(SYMBOLS[a] for a in res['actions'])}"
                )
                chunks.put(res)
        except Exception as err:  # handed to the motor thread, which stops and raises it
            chunks.put(err)

    worker = threading.Thread(target=infer, daemon=True)
    worker.start()
    executed: list[int] = []

    def send() -> bool:
        frame = robot.observe()
        if frame is not None:
            frames.put(frame)
        return frame is not None

    try:
        more = send()
        for _ in range(max_requests if more else 0):  # a bounded loop
            res = chunks.get(timeout=timeout_s)
            if isinstance(res, Exception):
                raise res
            acts, sent = res["actions"], False
            for i, action in enumerate(acts):
                if not sent and not res["done"] and len(acts) - i == prefetch:
                    more, sent = send(), True  # the next request runs while the rest executes
                robot.execute(action)
                executed.append(action)
                time.sleep(action_s)
                if robot.done:
                    break
            if res["done"] or robot.done:
                break
            if not sent:
                more = send()
            if not more:
                break
    finally:
        frames.put(None)
        worker.join(timeout=timeout_s)
        client.delete(f"/sessions/{sid}")
        client.close()
    rtt = [r["rtt_ms"] for r in responses]
    if rtt:
        echo(
            f"{len(responses)} requests, {len(executed)} actions: rtt p50 {np.percentile(rtt, 50):.1f} ms, "
            f"p90 {np.percentile(rtt, 90):.1f} ms"
        )
    return {"session_id": sid, "actions": executed, "responses": responses}

"""Streaming deployment agent: one episode on a backend that many episodes may share.

    agent = StreamingAgent(build_agent(cfg), "Walk out of the kitchen and stop at the red box.")
    result = agent.step(rgb)  # -> StepResult: the actions to execute before the next frame

A backend (`models.Backend`) keeps its episode in its own attributes (the frame cache, the KV-cache
window, the action queue, the runner's next position). `models.EpisodeState` holds one episode's copy of
them; each `StreamingAgent.step` swaps its state into the backend under the backend's lock, runs it and
takes the state back, so episodes on one backend cannot interfere.
Pruners keep no state across model calls (`Pruner.reset` is per episode and a no-op for all).

Modes: `step` (one action per frame: the simulator loop of `eval.loop`, action for action) and
`chunk` (the rest of the model's plan per frame; the frame stands in for the observations of the
queued steps, as StreamVLN's real-world server does, so steps and windows advance per action).
"""

from __future__ import annotations

import threading
import time
import weakref
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from models import Backend

ACTION_NAMES = ("STOP", "FORWARD", "LEFT", "RIGHT")  # VLN-CE ids 0, 1, 2, 3
MODES = ("chunk", "step")
MAX_SIDE = 4096

_LOCKS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_LOCKS_GUARD = threading.Lock()


def backend_lock(backend) -> threading.Lock:
    """The one lock that serialises every use of `backend` by streaming agents."""
    with _LOCKS_GUARD:
        return _LOCKS.setdefault(backend, threading.Lock())


class FrameError(ValueError):
    """A frame, depth map or pose the agent cannot take (wrong type, size or channel count)."""


def check_frame(rgb: Any, size: tuple[int, int] | None = None) -> np.ndarray:
    """`rgb` as a uint8 `(H, W, 3)` array with 1 <= H, W <= 4096 (and `(H, W) == size` if given)."""
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8:
        got = f"{type(rgb).__name__} {getattr(rgb, 'dtype', '')}".strip()
        raise FrameError(f"rgb must be a uint8 numpy array (H, W, 3), got {got}")
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        channels = 1 if rgb.ndim == 2 else (rgb.shape[2] if rgb.ndim == 3 else "?")
        raise FrameError(f"rgb must have 3 channels (H, W, 3), got shape {rgb.shape} ({channels} channels)")
    h, w = rgb.shape[:2]
    if not (1 <= h <= MAX_SIDE and 1 <= w <= MAX_SIDE):
        raise FrameError(f"rgb height and width must lie in [1, {MAX_SIDE}], got {h} x {w}")
    if size is not None and (h, w) != tuple(size):
        raise FrameError(f"rgb must be {size[0]} x {size[1]} (H x W) in this session, got {h} x {w}")
    return rgb


def check_depth_pose(depth: Any, pose: Any, size: tuple[int, int]) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Depth `(H, W)` or `(H, W, 1)` finite, of the frame's size; pose a 4 x 4 finite matrix (16 numbers)."""
    if depth is not None:
        depth = np.asarray(depth)
        if depth.ndim == 3 and depth.shape[2] == 1:
            depth = depth[..., 0]
        if depth.shape != tuple(size) or not np.issubdtype(depth.dtype, np.number):
            raise FrameError(f"depth must be a numeric (H, W) map of the frame's size {size}, got {depth.shape}")
        if not np.isfinite(depth).all():
            raise FrameError("depth must be finite (use 0 for missing readings)")
    if pose is not None:
        try:
            pose = np.asarray(pose, dtype=np.float64).reshape(4, 4)
        except (TypeError, ValueError) as err:
            raise FrameError(f"pose must be a 4 x 4 matrix (16 numbers), got {np.shape(pose)}") from err
        if not np.isfinite(pose).all():
            raise FrameError("pose must be finite")
    return depth, pose


@dataclass
class StepResult:
    """What one frame gives: the actions to execute (VLN-CE ids and names), whether the model ran,
    the time in the agent (ms, lock wait excluded), the kept tokens of the model call (None: no call
    or no visual pruning), the call's raw output, the episode's steps so far and whether it stopped."""

    actions: list[int]
    action_names: list[str]
    model_called: bool
    latency_ms: float
    kept_current: int | None
    kept_history: int | None
    output: str | None
    steps: int
    done: bool

    def to_dict(self) -> dict:
        return asdict(self)


class StreamingAgent:
    """One episode of `backend` (a StreamVLN / NaVILA agent, possibly shared): `step(rgb)` -> the
    actions to execute before the next frame. `max_steps` bounds the episode (VLN-CE: 500);
    `image_size` fixes the frame size (default: the first frame's). The episode ends at STOP, at
    `max_steps` or when a step raises."""

    def __init__(
        self,
        backend,
        instruction: str,
        mode: str = "chunk",
        max_steps: int = 500,
        image_size: tuple[int, int] | None = None,
    ):
        if not isinstance(backend, Backend):
            raise TypeError(f"backend must be a models.Backend, got {type(backend).__name__}")
        if not isinstance(instruction, str) or not instruction.strip():
            raise ValueError(f"instruction must be a non-empty string, got {instruction!r:.80}")
        backend.check_instruction(instruction)
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
        self.backend, self.instruction, self.mode, self.max_steps = backend, instruction, mode, max_steps
        self.image_size = None if image_size is None else tuple(int(s) for s in image_size)
        self.lock = backend_lock(backend)
        self.steps, self.done, self.failed = 0, False, False
        with self.lock:
            self.state = backend.new_episode(instruction)

    def step(self, rgb: np.ndarray, depth: Any = None, pose: Any = None) -> StepResult:
        """Observe one RGB frame (optional depth and 4 x 4 pose, checked and passed on to backends that
        declare them in `OBSERVATIONS`) and return the actions to execute before the next frame."""
        if self.done:
            reason = "called STOP" if self.steps < self.max_steps else f"reached max_steps={self.max_steps}"
            reason = "a step failed" if self.failed else reason
            raise RuntimeError(f"episode is over ({reason} after {self.steps} steps); start a new one")
        rgb = check_frame(rgb, self.image_size)
        self.image_size = self.image_size or rgb.shape[:2]
        depth, pose = check_depth_pose(depth, pose, self.image_size)
        kwargs = {k: v for k, v in (("depth", depth), ("pose", pose)) if k in self.backend.OBSERVATIONS}
        with self.lock:
            start = time.perf_counter()
            self.backend.restore_episode(self.state)
            before = self.backend.last_call
            try:
                actions = [self.backend.act(rgb, **kwargs)]
                call = self.backend.last_call
                while (
                    self.mode == "chunk"
                    and actions[-1] != 0
                    and self.backend.queue
                    and self.steps + len(actions) < self.max_steps
                ):
                    actions.append(self.backend.act(rgb, **kwargs))
            except BaseException:  # the episode state may be half-updated: the episode ends here
                self.done = self.failed = True
                raise
            self.state = self.backend.episode_state()
            latency = (time.perf_counter() - start) * 1e3
        self.steps += len(actions)
        self.done = actions[-1] == 0 or self.steps >= self.max_steps
        called = call is not before
        kept_cur = call.kept_current if called else None
        kept_hist = call.kept_history if called else None
        return StepResult(
            actions=actions,
            action_names=[ACTION_NAMES[a] for a in actions],
            model_called=called,
            latency_ms=latency,
            kept_current=None if kept_cur is None else len(kept_cur),
            kept_history=None if kept_hist is None else len(kept_hist),
            output=call.output if called else None,
            steps=self.steps,
            done=self.done,
        )

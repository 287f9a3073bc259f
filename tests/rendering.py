"""Skip tests that need MiniWorld frames on machines that cannot render them (no EGL or no miniworld)."""

import functools

import pytest


def _cannot_render(err: BaseException) -> bool:
    """Whether `err` says this machine lacks what rendering needs: the miniworld / pyglet packages or the EGL
    libraries (ImportError, OSError), or a GL context or display (an exception of pyglet's own)."""
    return isinstance(err, (ImportError, OSError)) or type(err).__module__.split(".")[0] == "pyglet"


@functools.cache
def _render_error() -> str | None:
    """Why a small MiniWorld episode cannot be reset and rendered here, or None (checked once a process). Any
    other error is the env's own and is raised, so that a regression fails the tests instead of skipping them."""
    try:
        from eval.envs.miniworld import MiniWorldVLN, load_miniworld

        MiniWorldVLN(image_size=16).reset(load_miniworld("val_unseen", 1)[0])
    except Exception as err:
        if not _cannot_render(err):
            raise
        return f"{type(err).__name__}: {err}"
    return None


def skip_unless_miniworld_renders() -> None:
    """Skip the calling test where MiniWorld cannot render; errors of the env or the test's own code fail it."""
    err = _render_error()
    if err is not None:
        pytest.skip(f"MiniWorld cannot render here: {err}")

"""Skip tests that need MiniWorld frames on machines that cannot render them (no EGL or no miniworld)."""

import functools

import pytest


@functools.cache
def _render_error() -> str | None:
    """Why a small MiniWorld episode cannot be reset and rendered here, or None (checked once a process)."""
    try:
        from eval.envs.miniworld import MiniWorldVLN, load_miniworld

        MiniWorldVLN(image_size=16).reset(load_miniworld("val_unseen", 1)[0])
    except Exception as err:  # no EGL / miniworld on this machine
        return f"{type(err).__name__}: {err}"
    return None


def skip_unless_miniworld_renders() -> None:
    """Skip the calling test where MiniWorld cannot render; errors of the test's own code still fail it."""
    err = _render_error()
    if err is not None:
        pytest.skip(f"MiniWorld cannot render here: {err}")

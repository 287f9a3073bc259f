"""The command-line leaves under tools/ in tests: their names without running them, or a run with arguments."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

TOOLS = Path(__file__).resolve().parents[1] / "tools"


def script(name: str) -> dict:
    """The globals of `tools/<name>.py`, loaded without running its `__main__` block."""
    return runpy.run_path(str(TOOLS / f"{name}.py"), run_name=f"tools_{name}")


def run_script(name: str, argv: list[str]):
    """Run `tools/<name>.py` with `argv` as `python tools/<name>.py ...` would; returns what its `main` returns
    (a `SystemExit` propagates)."""
    old = sys.argv
    sys.argv = [str(TOOLS / f"{name}.py"), *map(str, argv)]
    try:
        return script(name)["main"]()
    finally:
        sys.argv = old

"""Where the project's files are: paths in configs are relative to the project root."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def project_path(path: str | Path) -> Path:
    """`path` as given when it exists or is absolute, else relative to the project root (the shipped zoo
    agent or data, named from another working folder)."""
    path = Path(path)
    if not path.is_absolute() and not path.exists() and (ROOT / path).exists():
        return ROOT / path
    return path

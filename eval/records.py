"""A run folder's records: `episodes.jsonl` (one JSON line per finished episode, appended, flushed and
synced) and `summary.json`. Reopening a folder resumes it: finished episodes are known, a truncated
last line (an interrupted write) is dropped with a warning, nothing finished is lost."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

from .metrics import aggregate


def read_jsonl(path: Path) -> tuple[list[dict], int | None]:
    """The records of a JSON-lines file and, when its last line is truncated (an interrupted write), the byte
    length of the complete lines before it (else None). Invalid JSON before the last line raises, naming the
    file and the line."""
    lines = path.read_bytes().split(b"\n")
    records, good = [], 0
    for i, line in enumerate(lines):
        if line.strip():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                if any(x.strip() for x in lines[i + 1 :]):
                    raise ValueError(f"{path}: line {i + 1} is not valid JSON (and is not the last line)")
                return records, good
        good += len(line) + 1
    return records, None


SHARDS = "episodes.*.jsonl"  # a worker's or torchrun rank's records, before `eval.distributed.merge_shards`


def shards_of(folder: Path) -> list[Path]:
    """The shards (`episodes.<name>.jsonl`) in a run folder, by name."""
    return sorted(Path(folder).glob(SHARDS))


class RunLog:
    def __init__(self, folder: str | Path, name: str = "episodes.jsonl"):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / name
        self.records = self._load()

    def _load(self) -> list[dict]:
        if not self.path.exists():
            return []
        records, truncated = read_jsonl(self.path)
        if truncated is not None:
            warnings.warn(f"{self.path}: dropping a truncated last line (an interrupted write)", stacklevel=2)
            with open(self.path, "r+b") as f:
                f.truncate(truncated)
        return records

    def done_ids(self) -> set[str]:
        """Episode ids already recorded."""
        return {str(r["episode_id"]) for r in self.records}

    def append(self, record: dict) -> None:
        """Append one finished episode and make it durable before returning."""
        if "episode_id" not in record:
            raise ValueError("an episode record needs an 'episode_id'")
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(record, ensure_ascii=False) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.records.append(record)

    def write_summary(self, **extra) -> dict:
        """Means over the recorded episodes (rates x100) plus `extra`, written atomically."""
        summary = {**aggregate(self.records), **extra}
        tmp = self.folder / "summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2))
        tmp.replace(self.folder / "summary.json")
        return summary

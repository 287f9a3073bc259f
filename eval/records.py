"""A run folder's records: `episodes.jsonl` (one JSON line per finished episode, appended, flushed and
synced) and `summary.json`. Reopening a folder resumes it: finished episodes are known, a truncated
last line (an interrupted write) is dropped with a warning, nothing finished is lost."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

from .metrics import aggregate


def read_jsonl(path: Path, required: tuple[str, ...] = ()) -> tuple[list[dict], int | None]:
    """The records of a JSON-lines file and, when its last line is truncated (an interrupted write), the byte
    length of the complete lines before it (else None). Invalid JSON before the last line, or a line that is not
    a JSON object with every `required` key, raises, naming the file and the line."""
    lines = path.read_bytes().split(b"\n")
    records, good = [], 0
    for i, line in enumerate(lines):
        if line.strip():
            try:
                record = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                if any(x.strip() for x in lines[i + 1 :]):
                    raise ValueError(f"{path}: line {i + 1} is not valid JSON (and is not the last line)") from None
                return records, good
            missing = [k for k in required if k not in record] if isinstance(record, dict) else None
            if missing is None or missing:
                what = f"a JSON {_json_type(record)}" if missing is None else f"missing {', '.join(missing)}"
                raise ValueError(
                    f"{path}: line {i + 1} is not an episode record ({what}; a record is a JSON object with "
                    f"{', '.join(required)}); remove the line or start over (start_over=true)"
                )
            records.append(record)
        good += len(line) + 1
    return records, None


RECORD_KEYS = ("episode_id", "success", "spl")  # what every episode record holds (the loop reads these)
SHARDS = "episodes.*.jsonl"  # a worker's or torchrun rank's records, before `eval.distributed.merge_shards`


def shards_of(folder: Path) -> list[Path]:
    """The shards (`episodes.<name>.jsonl`) in a run folder, by name."""
    return sorted(Path(folder).glob(SHARDS))


def _json_type(value) -> str:
    if value is None or isinstance(value, bool):
        return "null" if value is None else "boolean"
    return {list: "array", str: "string", int: "number", float: "number"}.get(type(value), type(value).__name__)


class RunLog:
    def __init__(self, folder: str | Path, name: str = "episodes.jsonl"):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / name
        self.records = self._load()

    def _load(self) -> list[dict]:
        if not self.path.exists():
            return []
        records, truncated = read_jsonl(self.path, RECORD_KEYS)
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

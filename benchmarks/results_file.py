"""Where a benchmark's rows for one device live, and how a run's rows join the ones already there."""

import json
import re
from pathlib import Path
from typing import Callable, Hashable


def device_path(out_dir: str | Path, prefix: str, device: str) -> Path:
    """`out_dir/<prefix>-<device>.json`, the device name as a lowercase slug (one file per device)."""
    return Path(out_dir) / f"{prefix}-{re.sub(r'[^A-Za-z0-9]+', '-', device).strip('-').lower()}.json"


def merge_rows(path: Path, rows: list[dict], key: Callable[[dict], Hashable]) -> list[dict]:
    """The rows already in `path` (none if it does not exist) that `rows` do not replace by `key`,
    then `rows`: a run of some settings keeps the file's other settings."""
    new = {key(r) for r in rows}
    old = json.loads(path.read_text()) if path.exists() else []
    return [r for r in old if key(r) not in new] + rows

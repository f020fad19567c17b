"""Shared by the ``bench_*.py`` scripts: results are appended as one JSON line per run."""

from __future__ import annotations

import json
from pathlib import Path


def append_row(path: Path, record: dict) -> None:
    """Append ``record`` as a JSON line to ``path`` (its folder is created) and say so."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")
    print(f"  appended a row to {path}")

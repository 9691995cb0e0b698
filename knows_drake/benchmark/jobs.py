"""The benchmark scripts' JSON-lines records read back (a re-run skips the episodes already
there); the scripts run their episodes through knows_drake.workers.run_jobs."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path


def read_results(path: Path) -> list[dict]:
    """The records of a JSON-lines file, none where it does not exist."""
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        if line.strip():
            with contextlib.suppress(json.JSONDecodeError):  # a line cut short by a kill
                records.append(json.loads(line))
    return records

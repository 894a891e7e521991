"""The checkpoint's JSON files, read with one-line CheckpointErrors."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from memvln_edge.errors import CheckpointError


def _read_json(path: Path, required: bool) -> Any:
    if not path.is_file():
        if required:
            raise CheckpointError(
                f"{path}: file is missing; expected it in the checkpoint directory"
            )
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: invalid JSON ({exc}); expected a JSON object") from None
    except RecursionError:  # deeper than the json module's own limit (about 1000 levels)
        raise CheckpointError(f"{path}: nested too deeply; expected a JSON object") from None
    if not isinstance(data, dict):  # every checkpoint JSON file is an object
        raise CheckpointError(f"{path}: a JSON {type(data).__name__}; expected a JSON object")
    return data


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)

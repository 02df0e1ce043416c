"""JSON documents the tools read back (model headers, session manifests, calibration files): one object per
file, and a one-line error naming the file when it is not one."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from cbm.errors import InputError
from cbm.io.bounded import read_bytes_bounded

MAX_JSON_BYTES = 256 * 1024 * 1024  # a session manifest of a long capture is a few MB; this is no JSON of ours


def read_json_object(path: str | os.PathLike[str], error: type[Exception] = InputError,
                     max_bytes: int = MAX_JSON_BYTES) -> dict[str, Any]:
    """The JSON object in ``path``; ``error`` ("FILE: not valid JSON (...)" / "FILE: expected a JSON object")
    when the file is not UTF-8 JSON, holds another JSON value, is not a regular file or is larger than
    ``max_bytes``. The caller checks that the file exists."""
    p = Path(path)
    try:
        doc = json.loads(read_bytes_bounded(p, max_bytes, "JSON file", error).decode("utf-8"))
    except RecursionError:
        raise error(f"{p}: not valid JSON (nested too deeply)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{p}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise error(f"{p}: expected a JSON object, got {type(doc).__name__}")
    return doc

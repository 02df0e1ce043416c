"""JSON documents the tools read back (model headers, session manifests, calibration files): one object per
file, and a one-line error naming the file when it is not one."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from cbm.errors import InputError


def read_json_object(path: str | os.PathLike[str], error: type[Exception] = InputError) -> dict[str, Any]:
    """The JSON object in ``path``; ``error`` ("FILE: not valid JSON (...)" / "FILE: expected a JSON object")
    when the file is not UTF-8 JSON or holds another JSON value. The caller checks that the file exists."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{p}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise error(f"{p}: expected a JSON object, got {type(doc).__name__}")
    return doc

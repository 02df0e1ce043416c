"""YAML config files validated by pydantic, with errors that name file, line and field.

`load_yaml_model(path, Model)` parses the YAML keeping the line of every key and value, validates with
`Model.model_validate`, and turns the first validation error into one line::

    rig.yaml:7: arm.azimuth.max_deg: expected a valid number, got 'ninety'

Further errors follow on the next lines (the CLI prints only the first). Duplicate keys, which PyYAML
silently accepts, are errors too.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from rig.errors import ConfigError

M = TypeVar("M", bound=BaseModel)

Loc = tuple[int | str, ...]


def load_yaml_model(path: str | Path, model: type[M]) -> M:
    """Read `path` and validate it as `model`; raises `ConfigError("file:line: field: ...")`."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read: {exc}") from None
    return parse_yaml_model(text, model, name=str(p))


def parse_yaml_model(text: str, model: type[M], name: str = "<string>") -> M:
    """`load_yaml_model` on text already read; `name` stands for the file in messages."""
    data, lines = parse_yaml_with_lines(text, name)
    if data is None:
        data = {}
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, data, lines, name)) from None


def parse_yaml_with_lines(text: str, name: str = "<string>") -> tuple[Any, dict[Loc, int]]:
    """Parse YAML into plain Python data plus a map from key path to 1-based line number."""
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark is not None else 1
        raise ConfigError(f"{name}:{line}: invalid YAML: {exc.problem or exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{name}: invalid YAML: {exc}") from None
    lines: dict[Loc, int] = {}
    if node is None:
        return None, lines
    loader = yaml.SafeLoader("")
    try:
        return _build(node, (), lines, loader, name), lines
    except yaml.MarkedYAMLError as exc:  # e.g. an unknown tag (!foo, !!python/object) or a bare '='
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark is not None else 1
        raise ConfigError(f"{name}:{line}: invalid YAML: {exc.problem or exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{name}: invalid YAML: {exc}") from None
    finally:
        loader.dispose()


def _build(node: yaml.Node, loc: Loc, lines: dict[Loc, int], loader: yaml.SafeLoader, name: str) -> Any:
    lines.setdefault(loc, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        out: dict[Any, Any] = {}
        for knode, vnode in node.value:
            key = loader.construct_object(knode, deep=True)
            if isinstance(key, list | dict):
                raise ConfigError(
                    f"{name}:{knode.start_mark.line + 1}: {_dotted(loc) or '<top>'}: "
                    "expected a plain key, got a collection"
                )
            if key in out:
                raise ConfigError(
                    f"{name}:{knode.start_mark.line + 1}: {_dotted((*loc, key))}: duplicate key"
                )
            sub = (*loc, key)
            lines[sub] = knode.start_mark.line + 1
            out[key] = _build(vnode, sub, lines, loader, name)
        return out
    if isinstance(node, yaml.SequenceNode):
        items = []
        for i, item in enumerate(node.value):
            lines[(*loc, i)] = item.start_mark.line + 1
            items.append(_build(item, (*loc, i), lines, loader, name))
        return items
    return loader.construct_object(node, deep=True)


def _dotted(loc: Sequence[int | str]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def _data_loc(loc: Sequence[int | str], data: Any) -> tuple[Loc, bool]:
    """Map a pydantic error location onto the data: drop tagged-union tags and model-class names
    pydantic inserts, and say whether the full path exists in the data."""
    out: list[int | str] = []
    cur = data
    exists = True
    for part in loc:
        if isinstance(cur, Mapping) and part in cur:
            out.append(part)
            cur = cur[part]
        elif isinstance(cur, list) and isinstance(part, int) and 0 <= part < len(cur):
            out.append(part)
            cur = cur[part]
        elif isinstance(cur, Mapping) and isinstance(part, str) and part in {str(v) for v in cur.values()}:
            continue  # a discriminated union's tag, e.g. ('arm', 'grbl', 'port')
        elif isinstance(part, str) and (part[:1].isupper() or part.startswith(("function-", "union["))):
            continue  # a union member's class name or a validator wrapper
        else:
            out.append(part)
            exists = False
            cur = None
    return tuple(out), exists


def format_validation_error(exc: ValidationError, data: Any, lines: Mapping[Loc, int], name: str) -> str:
    msgs = []
    for err in exc.errors(include_url=False):
        loc, exists = _data_loc(err["loc"], data)
        etype = err["type"]
        if etype in ("union_tag_invalid", "union_tag_not_found"):
            tag = err.get("ctx", {}).get("discriminator", "'driver'").strip("'")
            loc = (*loc, tag)
        # the deepest location that is in the file gives the line
        line = next((lines[loc[:i]] for i in range(len(loc), -1, -1) if loc[:i] in lines), 1)
        field = _dotted(loc) or "<top>"
        msgs.append(f"{name}:{line}: {field}: {_describe(err, exists)}")
    return "\n".join(msgs)


def _describe(err: Any, exists: bool) -> str:
    etype, msg, value = err["type"], err["msg"], err.get("input")
    ctx = err.get("ctx", {})
    if etype == "missing":
        return "expected a value, got nothing (required field)"
    if etype == "extra_forbidden":
        return "expected no such field (unknown key; check spelling)"
    if etype == "union_tag_invalid":
        return f"expected one of {ctx.get('expected_tags')}, got {ctx.get('tag')!r}"
    if etype == "union_tag_not_found":
        return f"expected a {str(ctx.get('discriminator', 'driver')).strip(chr(39))} key, got none"
    if msg.startswith("Value error, "):
        text = msg[len("Value error, ") :]
        # a rule across fields: the offending values are in the message, the whole section is noise
        return text if isinstance(value, dict | list) else f"{text}, got {value!r}"
    text = msg[len("Input should be ") :] if msg.startswith("Input should be ") else msg
    return f"expected {text}, got {value!r}"

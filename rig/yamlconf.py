"""YAML config files validated by pydantic, with errors that name file, line and field.

`load_yaml_model(path, Model)` parses the YAML keeping the line of every key and value, validates with
`Model.model_validate`, and turns the first validation error into one line::

    rig.yaml:7: arm.azimuth.max_deg: expected a valid number, got 'ninety'

Further errors follow on the next lines (the CLI prints only the first). Duplicate keys, which PyYAML
silently accepts, are errors too.

Input is bounded: a file is read only if it is a regular file of at most `MAX_YAML_BYTES`, and the data it
expands to (aliases included: a "billion laughs" alias bomb) is cut at `MAX_NODES` values, of which at most
`MAX_ALIAS_NODES` may come from aliases, and at `MAX_DEPTH` levels of nesting.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from cbm.io.bounded import read_bytes_bounded
from rig.errors import ConfigError

M = TypeVar("M", bound=BaseModel)

MAX_YAML_BYTES = 8 * 1024 * 1024  # 10 000 positions take 0.5 MB
MAX_NODES = 2_000_000
MAX_ALIAS_NODES = 100_000
MAX_DEPTH = 100
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml's parser when built: 3x faster

Loc = tuple[int | str, ...]


def load_yaml_model(path: str | Path, model: type[M]) -> M:
    """Read `path` and validate it as `model`; raises `ConfigError("file:line: field: ...")`."""
    p = Path(path)
    return parse_yaml_model(read_yaml_text(p), model, name=str(p))


def read_yaml_text(path: str | Path) -> str:
    """The text of a YAML file: a regular UTF-8 file of at most `MAX_YAML_BYTES`, else `ConfigError`."""
    p = Path(path)
    try:
        raw = read_bytes_bounded(p, MAX_YAML_BYTES, "YAML file", ConfigError)
        return raw.decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except (IsADirectoryError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read: {exc}") from None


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
        node = yaml.compose(text, Loader=_LOADER)
    except RecursionError:
        raise ConfigError(f"{name}: invalid YAML: nested more than the parser can follow") from None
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
        return _Builder(lines, loader, name).build(node, ()), lines
    except yaml.MarkedYAMLError as exc:  # e.g. an unknown tag (!foo, !!python/object) or a bare '='
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark is not None else 1
        raise ConfigError(f"{name}:{line}: invalid YAML: {exc.problem or exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{name}: invalid YAML: {exc}") from None
    finally:
        loader.dispose()


class _Builder:
    """Plain data from a composed YAML node graph, with the line of every key path, within the limits."""

    def __init__(self, lines: dict[Loc, int], loader: yaml.SafeLoader, name: str) -> None:
        self.lines, self.loader, self.name = lines, loader, name
        self.seen: set[int] = set()
        self.nodes = 0
        self.aliased = 0

    def _count(self, node: yaml.Node, loc: Loc) -> None:
        line = node.start_mark.line + 1
        self.nodes += 1
        if id(node) in self.seen:  # a node met again is an alias's expansion
            self.aliased += 1
            if self.aliased > MAX_ALIAS_NODES:
                raise ConfigError(f"{self.name}:{line}: {_dotted(loc) or '<top>'}: aliases expand to more than "
                                  f"{MAX_ALIAS_NODES} values (an alias bomb?); write the values out")
        else:
            self.seen.add(id(node))
        if self.nodes > MAX_NODES:
            raise ConfigError(f"{self.name}:{line}: more than {MAX_NODES} values; too large for a config file")
        if len(loc) > MAX_DEPTH:
            raise ConfigError(f"{self.name}:{line}: nested more than {MAX_DEPTH} levels deep "
                              "(a recursive alias?)")

    def build(self, node: yaml.Node, loc: Loc) -> Any:
        self._count(node, loc)
        lines, loader, name = self.lines, self.loader, self.name
        lines.setdefault(loc, node.start_mark.line + 1)
        if isinstance(node, yaml.MappingNode):
            out: dict[Any, Any] = {}
            for knode, vnode in node.value:
                if isinstance(knode, yaml.MappingNode | yaml.SequenceNode):
                    raise ConfigError(
                        f"{name}:{knode.start_mark.line + 1}: {_dotted(loc) or '<top>'}: "
                        "expected a plain key, got a collection"
                    )
                key = loader.construct_object(knode, deep=True)
                if key in out:
                    raise ConfigError(
                        f"{name}:{knode.start_mark.line + 1}: {_dotted((*loc, key))}: duplicate key"
                    )
                sub = (*loc, key)
                lines[sub] = knode.start_mark.line + 1
                out[key] = self.build(vnode, sub)
            return out
        if isinstance(node, yaml.SequenceNode):
            items = []
            for i, item in enumerate(node.value):
                lines[(*loc, i)] = item.start_mark.line + 1
                items.append(self.build(item, (*loc, i)))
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


def option_error(exc: ValidationError, options: Mapping[str, str]) -> str:
    """The first validation error of a model built from command-line options, as one line
    ``--step: expected a value greater than or equal to 1, got 0``; ``options`` maps field names to the
    options that set them (a rule across fields names them all: ``--square/--step: ...``)."""
    err = exc.errors(include_url=False)[0]
    field = str(err["loc"][0]) if err["loc"] else ""
    opt = options.get(field) or "/".join(options.values())
    return f"{opt}: {_describe(err, True)}"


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

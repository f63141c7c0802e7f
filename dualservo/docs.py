"""The problem-file reference, generated from the schema: ``python -m dualservo.docs``.

Walks the pydantic models of :mod:`dualservo.problem` through their JSON schema, table
by table (nested tables and arrays of tables included), and prints one Markdown table
per TOML table: key, type, unit, default, allowed values and description. ``make docs``
writes the output to ``docs/problems.md``; a test checks that file is up to date.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

from pydantic import BaseModel

from dualservo.problem import Problem

__all__ = ["FieldDoc", "TableDoc", "problem_tables", "render_markdown", "main"]

_INTRO = """\
# Problem files

<!-- Generated from dualservo/problem.py by `python -m dualservo.docs` (`make docs`). -->

One TOML file per design problem in `problems/`. Every key is checked when the file is
loaded: an unknown key, a wrong type (no implicit conversion: `1` is not a float, write
`1.0`), NaN or infinity, or a value out of range is bad input, reported as one line
`error: FILE: KEY: reason` per error (`dualservo check FILE ...` validates without running).

`extends = "other.toml"` (a path relative to the file) starts from another problem:
tables are merged key by key with this file's, `[[assumptions]]` by their `key`, any
other value (arrays included) is replaced by this file's. Keys that give one quantity
in two forms (`input_delay_s` or `input_delay_samples`; the `_nm` and `_track` keys of
`[disturbances]`) are exclusive: a file gives at most one, and the one it gives replaces
the base's in either form. A file name in a problem file is relative to the file that
gives it.

Units are in the key's name (`_hz`, `_s`, `_track`, `_pct`, ...) or in brackets in its
description; `[-]` is dimensionless. A key without a default is required when its
table is present.
"""

# Unit read off a key's name when its description has none.
_NAME_UNITS = (
    ("_hz", "Hz"),
    ("_s", "s"),
    ("_db", "dB"),
    ("_deg", "deg"),
    ("_pct", "%TP"),
    ("_track", "track"),
    ("_samples", "samples"),
    ("_A", "A"),
    ("_V", "V"),
)
_UNIT_IN_TEXT = re.compile(r"\[([^\]\[]+)\]")


@dataclass(frozen=True)
class FieldDoc:
    """One key of a table, as documented."""

    key: str
    type: str
    unit: str
    default: str
    allowed: str
    description: str
    numeric: bool


@dataclass(frozen=True)
class TableDoc:
    """One TOML table (``[a.b]``) or array of tables (``[[a.b]]``)."""

    header: str
    description: str
    fields: tuple[FieldDoc, ...]


def _toml_value(v) -> str:
    """A Python value written as TOML (inline), for the default column."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        if not v:
            return "{}"
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, BaseModel):
        return _toml_value(v.model_dump(by_alias=True, exclude_none=True))
    raise TypeError(f"no TOML form for {type(v).__name__}")


def _bounds(s: dict) -> list[str]:
    out = []
    for key, op in (
        ("exclusiveMinimum", ">"),
        ("minimum", "≥"),
        ("exclusiveMaximum", "<"),
        ("maximum", "≤"),
    ):
        if key in s:
            out.append(f"{op} {s[key]}")
    if "minItems" in s and s.get("minItems") == s.get("maxItems"):
        out.append(f"exactly {s['minItems']} items")
    else:
        if "minItems" in s:
            out.append(f"at least {s['minItems']} item" + ("s" if s["minItems"] != 1 else ""))
        if "maxItems" in s:
            out.append(f"at most {s['maxItems']} items")
    if "pattern" in s:
        out.append(f"matches `{s['pattern']}`")
    if "enum" in s:
        out.append("one of " + ", ".join(f"`{_toml_value(e)}`" for e in s["enum"]))
    if "const" in s:
        out.append(f"`{_toml_value(s['const'])}`")
    return out


_SCALARS = {"number": "float", "integer": "integer", "string": "string", "boolean": "boolean"}


def _describe(s: dict) -> tuple[str, list[str], str | None, bool]:
    """(type, allowed values, name of a sub-model, is it numeric) of a property schema."""
    if "anyOf" in s:
        options = [o for o in s["anyOf"] if o.get("type") != "null"]
        if len(options) == 1 and len(options) < len(s["anyOf"]):
            t, allowed, sub, num = _describe(options[0])
            return t, allowed, sub, num
        parts = [_describe(o) for o in options]
        return (
            " or ".join(p[0] for p in parts),
            [a for p in parts for a in p[1]],
            None,
            any(p[3] for p in parts),
        )
    if "$ref" in s:
        name = s["$ref"].rsplit("/", 1)[1]
        return "table", [], name, False
    t = s.get("type")
    if t == "array":
        item_type, item_allowed, sub, num = _describe(s.get("items", {}))
        if sub is not None:
            return "array of tables", _bounds(s), sub, False
        allowed = _bounds(s) + [f"each {a}" for a in item_allowed]
        return f"array of {item_type}" if item_type else "array", allowed, None, num
    if t == "object":
        values = s.get("additionalProperties")
        if isinstance(values, dict) and "$ref" in values:
            return "tables by name", _bounds(s), values["$ref"].rsplit("/", 1)[1], False
        if isinstance(values, dict):
            vt = _describe(values)[0] or "any"
            return f"table of key → {vt}", _bounds(s), None, False
        return "table", _bounds(s), None, False
    if "const" in s or "enum" in s:
        kind = {str: "string", int: "integer", float: "float", bool: "boolean"}
        values = s.get("enum", [s.get("const")])
        return kind.get(type(values[0]), "value"), _bounds(s), None, False
    return _SCALARS.get(t, t or ""), _bounds(s), None, t in ("number", "integer")


def _unit(key: str, description: str, numeric: bool) -> str:
    found = _UNIT_IN_TEXT.findall(description)
    if numeric and found:
        return found[-1]
    for suffix, unit in _NAME_UNITS:
        if key.endswith(suffix):
            return unit
    return ""


def _default(model: type[BaseModel], name: str) -> str:
    info = model.model_fields[name]
    if info.is_required():
        return "required"
    value = info.get_default(call_default_factory=True)
    if value is None:
        return "absent"
    if isinstance(value, BaseModel) and all(
        not f.is_required() and getattr(value, n) == f.get_default(call_default_factory=True)
        for n, f in type(value).model_fields.items()
    ):
        return "its keys' defaults"
    return f"`{_toml_value(value)}`"


def _field_by_alias(model: type[BaseModel], key: str) -> str:
    for name, info in model.model_fields.items():
        if (info.alias or name) == key:
            return name
    raise KeyError(key)


def _tables(
    model: type[BaseModel], schema: dict, defs: dict, path: str, array: bool, description: str
) -> list[TableDoc]:
    """The table ``path`` holding ``model`` (its JSON ``schema``), then its sub-tables."""
    header = "top level" if not path else (f"[[{path}]]" if array else f"[{path}]")
    fields: list[FieldDoc] = []
    nested: list[TableDoc] = []
    sub_models = _sub_models(model)
    for key, prop in schema.get("properties", {}).items():
        name = _field_by_alias(model, key)
        t, allowed, sub, numeric = _describe(prop)
        text = model.model_fields[name].description or ""
        if sub is not None:
            sub_model = sub_models[sub]
            sub_text = _doc(sub_model) or text
            sub_path = f"{path}.{key}" if path else key
            if t == "tables by name":
                sub_path += ".NAME"
            is_array = t == "array of tables"
            nested += _tables(sub_model, defs[sub], defs, sub_path, is_array, sub_text)
            t = f"{t}, see `{'[[' + sub_path + ']]' if is_array else '[' + sub_path + ']'}`"
            text = text or sub_text
        fields.append(
            FieldDoc(
                key=key,
                type=t,
                unit=_unit(key, text, numeric),
                default=_default(model, name),
                allowed="; ".join(allowed),
                description=" ".join(text.split()),
                numeric=numeric,
            )
        )
    return [TableDoc(header, " ".join(description.split()), tuple(fields))] + nested


def _doc(model: type[BaseModel]) -> str:
    """A model's docstring, first paragraph, with RST literals made Markdown."""
    text = (model.__doc__ or "").strip().split("\n\n")[0]
    return " ".join(text.replace("``", "`").split())


def _sub_models(model: type[BaseModel]) -> dict[str, type[BaseModel]]:
    """The models a model's fields refer to, by class name (through Optional and list)."""
    out: dict[str, type[BaseModel]] = {}

    def visit(tp) -> None:
        if isinstance(tp, type) and issubclass(tp, BaseModel):
            out[tp.__name__] = tp
            return
        for arg in getattr(tp, "__args__", ()) or ():
            visit(arg)

    for info in model.model_fields.values():
        visit(info.annotation)
    return out


def problem_tables() -> list[TableDoc]:
    """Every table of a problem file, top level first, then depth first in key order."""
    schema = Problem.model_json_schema(by_alias=True)
    return _tables(Problem, schema, schema.get("$defs", {}), "", False, _doc(Problem))


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def render_markdown() -> str:
    """The whole reference page, ``docs/problems.md``."""
    lines = [_INTRO]
    for table in problem_tables():
        lines.append(f"## `{table.header}`" if table.header != "top level" else "## Top level")
        lines.append("")
        if table.description:
            lines += [table.description, ""]
        lines.append("| key | type | unit | default | allowed | description |")
        lines.append("| --- | --- | --- | --- | --- | --- |")
        for f in table.fields:
            row = (f"`{f.key}`", f.type, f.unit, f.default, f.allowed, f.description)
            lines.append("| " + " | ".join(_cell(c) for c in row) + " |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    print(render_markdown(), end="")


if __name__ == "__main__":
    main()

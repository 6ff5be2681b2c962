"""A rig as a TOML file with every key, its value and, as comments, what each key means.

What ``joint-calib rig`` prints: a valid rig file (``joint-calib rig`` accepts it and loads the
same rig), written from the validated rig and the field descriptions of its tables, so it lists
every key the rig has, defaults included. An optional key that is unset is shown commented out.
"""

from __future__ import annotations

import textwrap
import types
import typing
from typing import Any, get_args, get_origin

import tomli_w
from pydantic import BaseModel

from .rig import BoxLimits, PolygonLimits, Range, Rig

WIDTH = 100
Table = tuple[type[BaseModel], tuple[str, ...], str]
"""A table kept as a dict in the rig: (the model documenting it, keys to leave out, a note)."""


def _toml(value: Any) -> str:
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return tomli_w.dumps({"k": value}).strip().removeprefix("k = ")


def _toml_value(key: str, value: Any) -> str:
    name = key if key.replace("_", "").isalnum() else _toml(key)
    if key.endswith("address") and isinstance(value, int) and not isinstance(value, bool):
        return f"{name} = {value:#04x}"  # I2C addresses are written in hex in every data sheet
    return f"{name} = {_toml(value)}"


def _model_of(annotation: Any) -> type[BaseModel] | None:
    """The pydantic model an annotation holds (``X``, ``X | None``, ``list[X]``), if any."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    if get_origin(annotation) in (typing.Union, types.UnionType, list, typing.Annotated):
        for arg in get_args(annotation):
            model = _model_of(arg)
            if model is not None:
                return model
    return None


def _is_list_of_models(annotation: Any) -> bool:
    if get_origin(annotation) in (typing.Union, types.UnionType):
        return any(_is_list_of_models(a) for a in get_args(annotation))
    return get_origin(annotation) is list and _model_of(annotation) is not None


def _limits_model(value: dict[str, Any]) -> type[BaseModel]:
    return PolygonLimits if value.get("kind") == "polygon" else BoxLimits


def _comment(text: str | None) -> str:
    return f"# {text}" if text else ""


def _comments(text: str) -> list[str]:
    return textwrap.wrap(text, WIDTH - 2, initial_indent="# ", subsequent_indent="# ")


def _line(key: str, value: Any, doc: str | None) -> list[str]:
    text = _toml_value(key, value)
    comment = _comment(doc)
    if not comment:
        return [text]
    if len(text) + 2 + len(comment) <= WIDTH:
        return [f"{text}  {comment}"]
    return [*_comments(doc or ""), text]


def table_lines(
    name: str,
    model: type[BaseModel],
    data: dict[str, Any],
    *,
    header: str | None = None,
    skip: tuple[str, ...] = (),
    tables: dict[str, Table] | None = None,
) -> list[str]:
    """``[name]`` (or ``header``) and its keys; sub-tables follow their parent's keys.

    ``tables`` names sub-tables kept as plain dicts beside ``model``'s keys (a hardware backend's
    table, ``"magnetic.i2c"``) with the model that documents them, the keys of it to leave out,
    and a note shown when the table is absent; they follow the keys, by name.
    """
    tables = tables or {}
    lines = [header or f"[{name}]"]
    later: list[list[str]] = []
    for key, info in model.model_fields.items():
        if key in skip:
            continue
        value = data.get(key)
        doc = info.description
        sub_name = f"{name}.{key}"
        if value is None:
            if not info.is_required():
                lines += _comments(f"{key} (optional, unset): {doc or ''}".rstrip(": "))
            continue
        sub = _model_of(info.annotation)
        if sub is Range:
            lines += _line(key, [value["min"], value["max"]], doc)
        elif sub is not None and _is_list_of_models(info.annotation):
            for item in value:
                later.append(table_lines(sub_name, sub, item, header=f"[[{sub_name}]]"))
        elif sub is not None and isinstance(value, dict):
            if key == "limits":
                sub = _limits_model(value)
            later.append(table_lines(sub_name, sub, value))
        else:
            lines += _line(key, value, doc)
    # the section's hardware tables (not fields of its model), after its keys, by name
    for sub_name in sorted(t for t in tables if t.rpartition(".")[0] == name):
        sub_model, sub_skip, note = tables[sub_name]
        value = data.get(sub_name.rpartition(".")[2])
        if value is not None:
            later.append(table_lines(sub_name, sub_model, value, skip=sub_skip))
        else:
            lines += _comments(f"[{sub_name}]: {note}")
    for block in later:
        lines += ["", *block]
    return lines


def rig_toml(
    rig: Rig,
    *,
    title: str,
    tables: dict[str, Table] | None = None,
) -> str:
    """The rig as a commented TOML file (every key, defaults filled in)."""
    data = rig.to_dict()
    out = [
        f"# {title}",
        "# Every key with its value; comments say what a key means. Angles in rad, lengths in m,",
        "# fields in mT, times in s unless a key says otherwise.",
    ]
    for key, info in Rig.model_fields.items():
        value = data.get(key)
        if value is None:
            out += ["", *_comments(f"[{key}] (optional, unset): {info.description or ''}")]
            continue
        model = _model_of(info.annotation)
        if key == "limits":
            model = _limits_model(value)
        assert model is not None
        out += ["", *table_lines(key, model, value, tables=tables)]
    return "\n".join(out) + "\n"

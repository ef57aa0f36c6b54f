"""JSON Schemas of Foxglove's well-known messages, taken from the schemas foxglove-sdk ships.

foxglove-sdk (PyPI) ships each well-known message (``foxglove.Grid``, ``foxglove.LocationFix``,
``foxglove.Log``, ``foxglove.SceneUpdate`` ...) with its schema as a protobuf
``FileDescriptorSet`` only. Our recordings and the live station encode messages as JSON (so
that ``swarm-review`` and any MCAP tool read them without protobuf), and Foxglove reads JSON
well-known messages by the JSON Schema conventions of its own ``schemas/jsonschema`` files:
a timestamp or duration is ``{"sec", "nsec"}``, bytes are base64 strings, an enum is its
integer value. :func:`json_schema` applies exactly these conventions to the SDK's descriptors,
so the field names and types are the SDK's, never a copy that could drift.

The SDK (a 54 MB native library, about 12 MB resident with protobuf) never loads into a
field process for this: unless the process has imported it already (the station, for its
server), each schema is derived once, by a short-lived child process
(``python -m protocol.foxglove_schemas NAME``), when the first ``foxglove.*`` message of that
kind is recorded (a map as ``foxglove.Grid``, a fix as ``foxglove.LocationFix``). A parent of
many such processes (the warmed parent of a simulated mission, ``sim.prefork``) derives them
all at once beforehand (:func:`preload_records`), so that the processes it forks start with
them.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from google.protobuf import descriptor_pb2

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
_DURATION = {
    "type": "object",
    "title": "duration",
    "properties": {
        "sec": {"type": "integer"},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}


class SchemaNotShipped(LookupError):
    """foxglove-sdk ships no message of that name."""


_CHILD_TIMEOUT_S = 120.0
_ROOT = Path(__file__).resolve().parents[1]


_DERIVED: dict[str, dict[str, Any]] = {}
"""The schemas this process holds, by full name (``foxglove.Grid``): derived here, by a
child, or inherited from the parent that forked this process."""


def _full(name: str) -> str:
    return f"foxglove.{name.removeprefix('foxglove.')}"


def json_schema(name: str) -> dict[str, Any]:
    """The JSON Schema of the well-known message ``name`` (``"foxglove.Grid"`` or ``"Grid"``),
    derived from the descriptor foxglove-sdk ships for it (in a child process unless the SDK
    is loaded here already: see the module docstring), once per process."""
    full = _full(name)
    if full not in _DERIVED:
        preload([full])
    return _DERIVED[full]


def preload(names: Iterable[str]) -> None:
    """Derive the schemas of ``names`` this process does not hold yet, all in one child (or
    here, if the SDK is loaded already); :class:`SchemaNotShipped` for a name the SDK lacks.

    Why: the child costs about 0.1 s of CPU, mostly its start and the SDK's import. Each of
    a paper-scale mission's 66 processes started one when it recorded its first map, all of
    them in the first seconds when the fleet comes back to its nodes at once."""
    todo = sorted({_full(n) for n in names} - _DERIVED.keys())
    if not todo:
        return
    if "foxglove" in sys.modules:
        _DERIVED.update((n, derive(n)) for n in todo)
        return
    _DERIVED.update(_derive_in_child(todo))


RECORDS = "--records"
"""The argument that asks the child for every Foxglove record kind's schema."""


def preload_records() -> None:
    """:func:`preload` of every Foxglove record kind (``protocol.foxglove_records``), for a
    parent that forks many recording processes. It imports nothing beyond the standard
    library here (the record kinds, pydantic and the SDK load in the child), so that a warmed
    parent's children stay as lean as their own imports make them (``runtime.lean``)."""
    if "foxglove" in sys.modules:
        preload(_record_schema_names())
    else:
        _DERIVED.update(_derive_in_child([RECORDS]))


def _record_schema_names() -> list[str]:
    from protocol.foxglove_records import FoxgloveRecord

    return [kind.mcap_schema_name for kind in FoxgloveRecord.__subclasses__()]


def _derive_in_child(args: list[str]) -> dict[str, dict[str, Any]]:
    """``python -m protocol.foxglove_schemas ARGS``'s answer, by full name."""
    import subprocess  # only now: a field process starts without it (runtime.lean)

    env = os.environ | {"PYTHONPATH": os.pathsep.join(
        p for p in (str(_ROOT), os.environ.get("PYTHONPATH", "")) if p)}
    child = subprocess.run([sys.executable, "-m", "protocol.foxglove_schemas", *args],
                           stdin=subprocess.DEVNULL, capture_output=True, text=True, env=env,
                           timeout=_CHILD_TIMEOUT_S, check=False)
    if child.returncode != 0:
        lines = child.stderr.strip().splitlines()
        raise SchemaNotShipped(lines[-1] if lines else f"deriving {', '.join(args)} failed "
                               f"(exit {child.returncode})")
    return json.loads(child.stdout)


def derive(name: str) -> dict[str, Any]:
    """:func:`json_schema` in this process (imports foxglove-sdk)."""
    from google.protobuf import descriptor_pb2

    short = name.removeprefix("foxglove.")
    message = _messages().get(f"foxglove.{short}")
    if message is None:
        raise SchemaNotShipped(f"foxglove-sdk {_sdk_version()} ships no foxglove.{short}")
    sdk_schema = message.get_schema()
    files = descriptor_pb2.FileDescriptorSet.FromString(sdk_schema.data)
    messages: dict[str, descriptor_pb2.DescriptorProto] = {}
    enums: dict[str, descriptor_pb2.EnumDescriptorProto] = {}
    for f in files.file:
        for m in f.message_type:
            _index(f"{f.package}.{m.name}", m, messages, enums)
        for e in f.enum_type:
            enums[f"{f.package}.{e.name}"] = e
    root = _message(sdk_schema.name, messages, enums)
    return {"title": sdk_schema.name, **root}


@functools.cache
def _messages() -> dict[str, Any]:
    """The SDK's message classes by schema name (``foxglove.GeoJSON`` is class ``GeoJson``)."""
    import foxglove.messages

    return {cls.get_schema().name: cls for cls in vars(foxglove.messages).values()
            if hasattr(cls, "get_schema")}


def _index(full: str, m: descriptor_pb2.DescriptorProto, messages: dict, enums: dict) -> None:
    messages[full] = m
    for nested in m.nested_type:
        _index(f"{full}.{nested.name}", nested, messages, enums)
    for e in m.enum_type:
        enums[f"{full}.{e.name}"] = e


def _message(full: str, messages: dict, enums: dict) -> dict[str, Any]:
    if full == "google.protobuf.Timestamp":
        return dict(_TIME)
    if full == "google.protobuf.Duration":
        return dict(_DURATION)
    properties = {}
    for field in messages[full].field:
        one = _field(field, messages, enums)
        properties[field.name] = (
            {"type": "array", "items": one} if field.label == field.LABEL_REPEATED else one
        )
    return {"type": "object", "properties": properties}


def _field(field: descriptor_pb2.FieldDescriptorProto, messages: dict, enums: dict) -> dict[str, Any]:
    _F = type(field)  # FieldDescriptorProto, whose class holds the enum values
    t = field.type
    if t == _F.TYPE_MESSAGE:
        name = field.type_name.lstrip(".")
        return {"title": name, **_message(name, messages, enums)}
    if t == _F.TYPE_ENUM:
        name = field.type_name.lstrip(".")
        return {"title": name,
                "oneOf": [{"title": v.name, "const": v.number} for v in enums[name].value]}
    if t in (_F.TYPE_DOUBLE, _F.TYPE_FLOAT):
        return {"type": "number"}
    if t in (_F.TYPE_INT32, _F.TYPE_INT64, _F.TYPE_UINT32, _F.TYPE_UINT64, _F.TYPE_SINT32,
             _F.TYPE_SINT64, _F.TYPE_FIXED32, _F.TYPE_FIXED64, _F.TYPE_SFIXED32,
             _F.TYPE_SFIXED64):
        return {"type": "integer"}
    if t == _F.TYPE_BOOL:
        return {"type": "boolean"}
    if t == _F.TYPE_STRING:
        return {"type": "string"}
    if t == _F.TYPE_BYTES:
        return {"type": "string", "contentEncoding": "base64"}
    raise SchemaNotShipped(f"field {field.name}: protobuf type {t} has no JSON mapping")


def _sdk_version() -> str:
    from importlib.metadata import version

    return version("foxglove-sdk")


def main(argv: list[str] | None = None) -> int:
    """``python -m protocol.foxglove_schemas NAME...`` (or ``--records``: every Foxglove
    record kind's): a JSON object on stdout, each full name (``foxglove.Grid``) to its
    schema."""
    args = sys.argv[1:] if argv is None else argv
    if not args:
        print(f"usage: python -m protocol.foxglove_schemas NAME... | {RECORDS}", file=sys.stderr)
        return 2
    names = _record_schema_names() if args == [RECORDS] else args
    try:
        print(json.dumps({_full(n): derive(n) for n in names}))
    except SchemaNotShipped as exc:
        print(exc, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

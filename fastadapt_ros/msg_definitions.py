"""Full ROS 2 message definitions (``ros2msg``) for MCAP schemas, from the installed .msg files.

An MCAP ``ros2msg`` schema is the type's .msg text followed by that of every type it uses,
each after a line of 80 ``=`` and ``MSG: <package>/msg/<Type>``, so a reader decodes the
messages without any ROS installation.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

PRIMITIVES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
})
SEPARATOR = "=" * 80


class MessageDefinitionError(LookupError):
    pass


def share_directories() -> list[Path]:
    """Where installed packages keep their interface files: the ROS 2 prefixes, then this Python's."""
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return [Path(p) / "share" for p in (*prefixes, sys.prefix)]


def msg_file(type_name: str) -> Path:
    package, _, name = _split(type_name)
    for share in share_directories():
        path = share / package / "msg" / f"{name}.msg"
        if path.is_file():
            return path
    raise MessageDefinitionError(
        f"no {package}/msg/{name}.msg under {', '.join(str(s) for s in share_directories())}")


def field_types(text: str, package: str) -> list[str]:
    """The message types (``pkg/msg/Type``) a .msg text's fields use, in order.

    Constants are always of primitive types, so every non-primitive type is a field's.
    """
    found = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        base = line.split()[0].split("[")[0].split("<=")[0]  # drop array and string bounds
        if base in PRIMITIVES:
            continue
        pkg, _, name = _split(base if "/" in base else f"{package}/{base}")
        found.append(f"{pkg}/msg/{name}")
    return found


def full_definition(type_name: str) -> str:
    """The ``ros2msg`` schema text of ``type_name`` (``pkg/msg/Type`` or ``pkg/Type``)."""
    package, _, name = _split(type_name)
    root = f"{package}/msg/{name}"
    texts: dict[str, str] = {}

    def visit(full_name: str) -> None:
        if full_name in texts:
            return
        text = msg_file(full_name).read_text()
        texts[full_name] = text
        for dependency in field_types(text, _split(full_name)[0]):
            visit(dependency)

    visit(root)
    parts = [texts.pop(root).rstrip("\n")]
    for dep_name, text in texts.items():
        parts.append(f"{SEPARATOR}\nMSG: {dep_name}\n{text.rstrip(chr(10))}")
    return "\n".join(parts) + "\n"


def _split(type_name: str) -> tuple[str, str, str]:
    parts = type_name.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return parts[0], "msg", parts[2]
    if len(parts) == 2:
        return parts[0], "msg", parts[1]
    raise MessageDefinitionError(f"not a message type name: {type_name!r} (expected pkg/msg/Type)")

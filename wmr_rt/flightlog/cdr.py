"""CDR (little-endian, the ROS 2 encoding) for the flight log's ros2msg schemas, compiled once per schema.

Only what the log's schemas use: the primitives, ``string``, fixed arrays ``T[N]``, sequences ``T[]`` and nested
messages (``std_msgs/Header``, ``builtin_interfaces/Time``) given in the schema text's ``MSG:`` sections. Alignment
is to each primitive's size from the start of the payload (after the 4-byte encapsulation header); a string is
its length (with the terminating NUL) as uint32, then its bytes and the NUL. The bytes are those of the reference
serializer of mcap-ros2-support (``tests/test_flight_log.py`` compares them on random messages of every channel).
Decoding stays with mcap-ros2-support's public ``DecoderFactory``.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

_PRIMITIVES: dict[str, tuple[str, int]] = {
    "bool": ("?", 1),
    "byte": ("B", 1),
    "char": ("B", 1),
    "uint8": ("B", 1),
    "int8": ("b", 1),
    "uint16": ("H", 2),
    "int16": ("h", 2),
    "uint32": ("I", 4),
    "int32": ("i", 4),
    "uint64": ("Q", 8),
    "int64": ("q", 8),
    "float32": ("f", 4),
    "float64": ("d", 8),
}
_HEADER = b"\x00\x01\x00\x00"  # CDR_LE encapsulation
_U32 = struct.Struct("<I")

Encode = Callable[[dict[str, Any]], bytes]
_Op = Callable[[bytearray, Any], None]


def _parse(schema_name: str, text: str) -> dict[str, list[tuple[str, str]]]:
    """{message type: [(field type, field name)]} of a ros2msg schema text and its ``MSG:`` sections."""
    defs: dict[str, list[tuple[str, str]]] = {}
    current = schema_name
    defs[current] = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line or line.startswith("==="):
            continue
        if line.startswith("MSG:"):
            current = line[4:].strip()
            defs[current] = []
            continue
        ftype, fname = line.split()[:2]
        defs[current].append((ftype, fname))
    return defs


def _align(buf: bytearray, size: int) -> None:
    pad = -(len(buf) - 4) % size
    if pad:
        buf.extend(bytes(pad))


def _primitive(fmt: str, size: int) -> _Op:
    packer = struct.Struct("<" + fmt)

    def op(buf: bytearray, value: Any) -> None:
        _align(buf, size)
        buf.extend(packer.pack(value))

    return op


def _string(buf: bytearray, value: Any) -> None:
    data = str(value).encode()
    _align(buf, 4)
    buf.extend(_U32.pack(len(data) + 1))
    buf.extend(data)
    buf.append(0)


def _compile(mtype: str, defs: dict[str, list[tuple[str, str]]], package: str) -> _Op:
    fields: list[tuple[str, _Op]] = []
    for ftype, fname in defs[mtype]:
        fields.append((fname, _field(ftype, defs, package)))

    def op(buf: bytearray, msg: Any) -> None:
        for fname, fop in fields:
            fop(buf, msg[fname])

    return op


def _element(base: str, defs: dict[str, list[tuple[str, str]]], package: str) -> _Op:
    if base in _PRIMITIVES:
        return _primitive(*_PRIMITIVES[base])
    if base == "string":
        return _string
    name = base if "/" in base else f"{package}/{base}"
    for candidate in (name, name.replace("/msg/", "/"), name.replace("/", "/msg/", 1)):
        if candidate in defs:
            return _compile(candidate, defs, candidate.split("/")[0])
    raise ValueError(f"ros2msg type {base!r} is not defined in the schema")


def _field(ftype: str, defs: dict[str, list[tuple[str, str]]], package: str) -> _Op:
    if ftype.endswith("]"):
        base, count = ftype[:-1].split("[")
        element = _element(base, defs, package)
        if count:  # a fixed array: its elements, no length
            n = int(count)

            def fixed(buf: bytearray, values: Any) -> None:
                if len(values) != n:
                    raise ValueError(f"{ftype}: {len(values)} elements")
                for v in values:
                    element(buf, v)

            return fixed

        def sequence(buf: bytearray, values: Any) -> None:
            _align(buf, 4)
            buf.extend(_U32.pack(len(values)))
            for v in values:
                element(buf, v)

        return sequence
    return _element(ftype, defs, package)


def encoder(schema_name: str, text: str) -> Encode:
    """The CDR encoder of messages of ``schema_name`` (a dict per message, nested dicts for nested messages)."""
    defs = _parse(schema_name, text)
    root = _compile(schema_name, defs, schema_name.split("/", maxsplit=1)[0])

    def encode(msg: dict[str, Any]) -> bytes:
        buf = bytearray(_HEADER)
        root(buf, msg)
        return bytes(buf)

    return encode

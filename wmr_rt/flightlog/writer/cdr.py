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


# --- fixed-size messages as numpy structured records -------------------------------------------------------------

_NUMPY: dict[str, str] = {
    "bool": "?",
    "byte": "u1",
    "char": "u1",
    "uint8": "u1",
    "int8": "i1",
    "uint16": "<u2",
    "int16": "<i2",
    "uint32": "<u4",
    "int32": "<i4",
    "uint64": "<u8",
    "int64": "<i8",
    "float32": "<f4",
    "float64": "<f8",
}


class FixedLayout:
    """The CDR bytes of a fixed-size message as one numpy structured record (compiled once per schema).

    A message is fixed-size when every sequence has a known length (``lengths``: field path -> count, e.g.
    ``{"cost": 10}``) and every string a known value (``strings``: field path -> text, e.g.
    ``{"header.frame_id": "can0"}``). Then each field sits at a fixed offset, and ``k`` messages are ``k`` records of
    :attr:`dtype`: filled column by column from numpy arrays (:meth:`empty` gives records with the constant parts,
    the encapsulation header, the sequence lengths and the strings, already written) and encoded or decoded all at
    once (``records.tobytes()``; ``np.frombuffer(data, layout.dtype)``). Field names are the dotted paths
    (``header.stamp.sec``); a sequence or fixed array is one field of shape ``(n,)``. The bytes equal
    :func:`encoder`'s for the same message (tested on random messages of every channel).
    """

    def __init__(
        self,
        schema_name: str,
        text: str,
        lengths: dict[str, int] | None = None,
        strings: dict[str, str] | None = None,
    ) -> None:
        import numpy as np

        self.schema_name = schema_name
        self.lengths = dict(lengths or {})
        self.strings = dict(strings or {})
        defs = _parse(schema_name, text)
        self._names: list[str] = []
        self._formats: list[Any] = []
        self._offsets: list[int] = []
        self._constants: list[tuple[str, Any]] = []
        self._pos = 0  # payload offset (after the 4-byte header)
        self._add("_encapsulation", "S4", -4, constant=_HEADER)
        self._message(schema_name, defs, schema_name.split("/", maxsplit=1)[0], "")
        self.dtype = np.dtype(
            {"names": self._names, "formats": self._formats, "offsets": self._offsets, "itemsize": 4 + self._pos}
        )
        self.size = self.dtype.itemsize
        self._template = np.zeros(1, self.dtype)
        for name, value in self._constants:
            self._template[name] = value
        self._template_bytes = self._template.tobytes()
        self.fields = [n for n in self._names if not n.startswith("_") and not n.endswith("._len")]

    def _add(self, name: str, fmt: Any, offset: int, constant: Any = None) -> None:
        self._names.append(name)
        self._formats.append(fmt)
        self._offsets.append(4 + offset)
        if constant is not None:
            self._constants.append((name, constant))

    def _align(self, size: int) -> None:
        self._pos += -self._pos % size

    def _message(self, mtype: str, defs: dict[str, list[tuple[str, str]]], package: str, prefix: str) -> None:
        for ftype, fname in defs[mtype]:
            self._field(ftype, f"{prefix}{fname}", defs, package)

    def _resolve(self, base: str, defs: dict[str, list[tuple[str, str]]], package: str) -> str:
        name = base if "/" in base else f"{package}/{base}"
        for candidate in (name, name.replace("/msg/", "/"), name.replace("/", "/msg/", 1)):
            if candidate in defs:
                return candidate
        raise ValueError(f"ros2msg type {base!r} is not defined in the schema")

    def _field(self, ftype: str, path: str, defs: dict[str, list[tuple[str, str]]], package: str) -> None:
        count: int | None = None
        base = ftype
        if ftype.endswith("]"):
            base, text = ftype[:-1].split("[")
            if text:
                count = int(text)
            else:
                if path not in self.lengths:
                    raise ValueError(f"{self.schema_name}: sequence {path} needs a fixed length")
                count = self.lengths[path]
                self._align(4)
                self._add(f"{path}._len", "<u4", self._pos, constant=count)
                self._pos += 4
        if base == "string":
            if count is not None:
                raise ValueError(f"{self.schema_name}: {path}: arrays of strings are not fixed-size")
            if path not in self.strings:
                raise ValueError(f"{self.schema_name}: string {path} needs a fixed value")
            data = self.strings[path].encode() + b"\0"
            self._align(4)
            self._add(f"{path}._len", "<u4", self._pos, constant=len(data))
            self._pos += 4
            self._add(path, f"S{len(data)}", self._pos, constant=data)
            self._pos += len(data)
            return
        if base in _NUMPY:
            size = _PRIMITIVES[base][1]
            self._align(size)
            fmt: Any = _NUMPY[base] if count is None else (_NUMPY[base], (count,))
            if count == 0:
                return  # an empty array: its length only
            self._add(path, fmt, self._pos)
            self._pos += size * (count or 1)
            return
        if count is not None:
            raise ValueError(f"{self.schema_name}: {path}: arrays of messages are not supported")
        sub = self._resolve(base, defs, package)
        self._message(sub, defs, sub.split("/")[0], f"{path}.")

    def empty(self, k: int) -> Any:
        """``k`` records with their constant parts written (the caller fills every field of :attr:`fields`)."""
        import numpy as np

        # From the template's bytes, padding included (a structured assignment would copy the fields only).
        return np.frombuffer(bytearray(self._template_bytes * k), self.dtype)

    def decode(self, data: bytes) -> Any:
        """Records of :attr:`dtype` over ``data`` (the concatenated CDR bytes of fixed-size messages); read-only."""
        import numpy as np

        return np.frombuffer(data, self.dtype)

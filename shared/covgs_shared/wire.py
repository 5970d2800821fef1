"""The covgs wire format: msgpack maps with a schema tag, and numpy arrays as typed blobs.

Every message is a msgpack map with at least::

    {"schema": "covgs.Image/1", "stamp": 1712.5, "seq": 42, ...}

A numpy array travels as ``{"dtype": "<f4", "shape": [h, w, 3], "data": <bytes>}`` with a numpy
dtype string and the bytes in C order. Decoding wraps the received buffer with
``np.frombuffer`` (no copy); the result is read-only, which is what a subscriber wants.

This module is pure: it knows msgpack and numpy, never zenoh. See ``shared/README.md``.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any, ClassVar, TypeVar, Union, get_args, get_origin, get_type_hints

import msgpack
import numpy as np

__all__ = [
    "WireError",
    "Message",
    "register",
    "encode",
    "decode",
    "decode_as",
    "array_to_wire",
    "array_from_wire",
    "schema_registry",
]

#: dtypes a peer may send; anything else (object arrays above all) is refused.
_ALLOWED_DTYPE_KINDS = frozenset("biuf")


class WireError(ValueError):
    """A payload that cannot be decoded: not msgpack, unknown schema/version, missing field.

    ``reason`` is a short machine-friendly tag (``not_msgpack``, ``not_a_map``,
    ``unknown_schema``, ``missing_field``, ``bad_field``, ``bad_array``) and ``field`` names
    the offending field when there is one.
    """

    def __init__(self, reason: str, detail: str, field: str | None = None) -> None:
        self.reason = reason
        self.field = field
        where = f" (field {field!r})" if field else ""
        super().__init__(f"{reason}{where}: {detail}")


@dataclasses.dataclass(kw_only=True)
class Message:
    """Base of every wire message. Subclasses set ``SCHEMA = "covgs.Name/version"``."""

    SCHEMA: ClassVar[str] = ""
    stamp: float = 0.0
    seq: int = 0

    def encode(self) -> bytes:
        return encode(self)


_M = TypeVar("_M", bound=Message)
_REGISTRY: dict[str, type[Message]] = {}
_HINTS: dict[type, dict[str, Any]] = {}


def register(cls: type[_M]) -> type[_M]:
    """Class decorator: make a message type decodable by its ``SCHEMA`` tag."""
    if not cls.SCHEMA or "/" not in cls.SCHEMA:
        raise TypeError(f"{cls.__name__}.SCHEMA must look like 'covgs.Name/1'")
    if cls.SCHEMA in _REGISTRY and _REGISTRY[cls.SCHEMA] is not cls:
        raise TypeError(f"schema {cls.SCHEMA} registered twice")
    _REGISTRY[cls.SCHEMA] = cls
    return cls


def schema_registry() -> Mapping[str, type[Message]]:
    return dict(_REGISTRY)


# ---------------------------------------------------------------------------- arrays


def array_to_wire(a: np.ndarray) -> dict[str, Any]:
    a = np.asarray(a)
    if a.dtype.kind not in _ALLOWED_DTYPE_KINDS:
        raise WireError("bad_array", f"dtype {a.dtype} cannot travel")
    if not a.flags.c_contiguous:
        a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.data.cast("B")}


def array_from_wire(obj: Any, field: str | None = None) -> np.ndarray:
    if not isinstance(obj, Mapping) or not {"dtype", "shape", "data"} <= obj.keys():
        raise WireError("bad_array", "expected a map with dtype, shape, data", field)
    try:
        dtype = np.dtype(obj["dtype"])
    except TypeError as e:
        raise WireError("bad_array", f"unknown dtype {obj['dtype']!r}", field) from e
    if dtype.kind not in _ALLOWED_DTYPE_KINDS:
        raise WireError("bad_array", f"dtype {dtype} not allowed", field)
    shape = obj["shape"]
    if not isinstance(shape, list | tuple) or not all(
        isinstance(s, int) and s >= 0 for s in shape
    ):
        raise WireError("bad_array", f"bad shape {shape!r}", field)
    data = obj["data"]
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError("bad_array", "data is not bytes", field)
    expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if len(data) != expected:
        raise WireError(
            "bad_array", f"{len(data)} bytes for shape {shape} of {dtype} ({expected})", field
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


# ---------------------------------------------------------------------------- values


def _to_wire(value: Any) -> Any:
    if isinstance(value, Message):
        raise TypeError("nested Message: use a plain dataclass for parts")
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_wire(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, np.ndarray):
        return array_to_wire(value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {str(k): _to_wire(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_to_wire(v) for v in value]
    return value


def _hints(cls: type) -> dict[str, Any]:
    h = _HINTS.get(cls)
    if h is None:
        h = get_type_hints(cls)
        _HINTS[cls] = h
    return h


def _is_optional(tp: Any) -> tuple[bool, Any]:
    origin = get_origin(tp)
    if origin is Union or origin is types.UnionType:
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) + 1 == len(get_args(tp)) and len(args) == 1:
            return True, args[0]
    return False, tp


def _from_wire(tp: Any, value: Any, field: str) -> Any:
    optional, inner = _is_optional(tp)
    if value is None:
        if optional or tp is Any:
            return None
        raise WireError("bad_field", "null for a required value", field)
    tp = inner
    if tp is Any:
        return value
    if tp is np.ndarray:
        return array_from_wire(value, field)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, Mapping):
            raise WireError("bad_field", f"expected a map for {tp.__name__}", field)
        return _build(tp, value, prefix=field + ".")
    origin = get_origin(tp)
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise WireError("bad_field", "expected a list", field)
        (item_tp, *_) = get_args(tp) or (Any,)
        return [_from_wire(item_tp, v, f"{field}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, Mapping):
            raise WireError("bad_field", "expected a map", field)
        _, val_tp = get_args(tp) or (str, Any)
        return {str(k): _from_wire(val_tp, v, f"{field}.{k}") for k, v in value.items()}
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise WireError("bad_field", f"expected a number, got {type(value).__name__}", field)
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise WireError("bad_field", f"expected an int, got {type(value).__name__}", field)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise WireError("bad_field", "expected a bool", field)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise WireError("bad_field", "expected a string", field)
        return value
    if tp is bytes:
        if not isinstance(value, bytes | bytearray | memoryview):
            raise WireError("bad_field", "expected bytes", field)
        return bytes(value)
    return value


def _build(cls: type, obj: Mapping[str, Any], prefix: str = "") -> Any:
    hints = _hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        name = prefix + f.name
        if f.name in obj:
            kwargs[f.name] = _from_wire(hints[f.name], obj[f.name], name)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise WireError("missing_field", f"{cls.__name__} needs it", name)
    try:
        inst = cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise WireError("bad_field", str(e), prefix.rstrip(".") or None) from e
    return inst


# ---------------------------------------------------------------------------- messages


def encode(msg: Message) -> bytes:
    """Serialise a registered message to msgpack bytes."""
    if type(msg).SCHEMA not in _REGISTRY:
        raise TypeError(f"{type(msg).__name__} is not a registered message")
    body = {f.name: _to_wire(getattr(msg, f.name)) for f in dataclasses.fields(msg)}
    body["schema"] = type(msg).SCHEMA
    out = msgpack.packb(body, use_bin_type=True)
    assert isinstance(out, bytes)
    return out


def _unpack(payload: bytes | bytearray | memoryview) -> Mapping[str, Any]:
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception as e:  # msgpack raises several unrelated types
        raise WireError("not_msgpack", f"{type(e).__name__}: {e}") from e
    if not isinstance(obj, Mapping):
        raise WireError("not_a_map", f"top level is {type(obj).__name__}")
    return obj


def decode(payload: bytes | bytearray | memoryview) -> Message:
    """Decode any registered message. Raises :class:`WireError` on anything malformed."""
    obj = _unpack(payload)
    schema = obj.get("schema")
    if not isinstance(schema, str):
        raise WireError("missing_field", "no schema tag", "schema")
    cls = _REGISTRY.get(schema)
    if cls is None:
        raise WireError("unknown_schema", f"{schema!r} is not known here")
    return typing.cast(Message, _build(cls, obj))


def decode_as(cls: type[_M], payload: bytes | bytearray | memoryview) -> _M:
    """Decode and check that the message is of type ``cls``."""
    msg = decode(payload)
    if not isinstance(msg, cls):
        raise WireError(
            "unknown_schema", f"expected {cls.SCHEMA}, got {type(msg).SCHEMA}", "schema"
        )
    return msg

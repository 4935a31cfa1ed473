"""Binary field codecs for :mod:`polyhop.deploy.messages` (the only bytes ↔ value layer).

Why a hand-written codec and not a schema library: every message is a frozen dataclass whose
fields are a few scalars, strings and numpy arrays. Arrays travel as their raw little-endian
bytes behind a dtype code and a shape, so a 1 kHz state costs one ``struct.pack`` per scalar and
one ``tobytes`` per array, and the receiver gets a zero-copy ``np.frombuffer`` view. A schema
library (protobuf, flatbuffers, capnp) would need a code generator and a copy per array; msgpack
would carry field names on the wire. The schema lives next to each field (``field(metadata=…)``)
and is versioned per message kind.

Layout of a field, all little-endian:

==========  ==============================================================================
codec       bytes
==========  ==============================================================================
``F64``     ``<d``
``I64``     ``<q``
``BOOL``    ``<B`` (0 or 1; anything else is rejected)
``STR``     ``<I`` length, UTF-8 bytes (at most ``max_len``)
``BYTES``   ``<I`` length, raw bytes (at most ``max_len``)
``ARRAY``   ``<B`` dtype code, ``<B`` ndim, ``<I`` × ndim shape, raw C-order bytes
``MAP``     ``<H`` count, then count × (``STR`` key, ``F64`` or ``I64`` value)
==========  ==============================================================================

Every read is bounds-checked: a truncated or oversized payload raises :class:`WireError`, never
``struct.error`` or an over-read.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

__all__ = [
    "WireError",
    "Reader",
    "Writer",
    "Codec",
    "F64",
    "I64",
    "BOOL",
    "STR",
    "BYTES",
    "ARRAY",
    "MAP_F64",
    "MAP_I64",
    "DTYPES",
]

DTYPES: tuple[str, ...] = ("<f8", "<f4", "<i8", "<i4", "<i2", "<u1", "<u2", "<u4", "<u8", "|b1")
"""Array dtypes that may travel; the wire carries the index into this tuple."""

_DTYPE_CODE = {np.dtype(d).str: i for i, d in enumerate(DTYPES)}
_D = struct.Struct("<d")
_Q = struct.Struct("<q")
_B = struct.Struct("<B")
_H = struct.Struct("<H")
_I = struct.Struct("<I")


class WireError(ValueError):
    """A payload that cannot be read with the expected schema.

    Attributes:
        reason: machine-readable category (``truncated``, ``dtype``, ``shape``, ``too_large``,
            ``not_finite``, ``utf8``, ``trailing``, ``value``).
        field: name of the field being read ("" if none).
    """

    def __init__(self, reason: str, detail: str, field: str = "") -> None:
        self.reason = reason
        self.field = field
        super().__init__(f"{field}: {detail}" if field else detail)


class Writer:
    """Appends encoded fields to a list of byte chunks; :meth:`getvalue` joins them once."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []

    def raw(self, b: bytes) -> None:
        self._parts.append(b)

    def getvalue(self) -> bytes:
        return b"".join(self._parts)


class Reader:
    """Bounds-checked cursor over a payload (``bytes`` or ``memoryview``)."""

    def __init__(self, buf: bytes | memoryview) -> None:
        self.buf = memoryview(buf)
        self.pos = 0

    def take(self, n: int, field: str) -> memoryview:
        if n < 0 or self.pos + n > len(self.buf):
            raise WireError(
                "truncated",
                f"needs {n} bytes at offset {self.pos}, payload has {len(self.buf)}",
                field,
            )
        out = self.buf[self.pos : self.pos + n]
        self.pos += n
        return out

    def unpack(self, s: struct.Struct, field: str) -> Any:
        return s.unpack(self.take(s.size, field))[0]

    def remaining(self) -> int:
        return len(self.buf) - self.pos


@dataclass(frozen=True)
class Codec:
    """How one dataclass field goes to and from bytes.

    Attributes:
        kind: ``f64``, ``i64``, ``bool``, ``str``, ``bytes``, ``array``, ``map_f64``, ``map_i64``.
        dtype: arrays only: the one accepted dtype (a :data:`DTYPES` entry).
        shape: arrays only: expected shape, ``None`` for a free axis.
        max_len: strings/bytes: maximum length in bytes; arrays: maximum element count;
            maps: maximum number of entries.
        finite: arrays and f64: reject NaN and ±inf.
    """

    kind: str
    dtype: Optional[str] = None
    shape: Optional[tuple[Optional[int], ...]] = None
    max_len: int = 1 << 16
    finite: bool = True

    # ------------------------------------------------------------------ python value checks
    def coerce(self, value: Any, field: str) -> Any:
        """Normalise a constructor argument (arrays to read-only contiguous, etc.).

        Raises:
            WireError: wrong type, shape, dtype or a non-finite value.
        """
        k = self.kind
        if k == "f64":
            if isinstance(value, bool) or not isinstance(
                value, (int, float, np.floating, np.integer)
            ):
                raise WireError("value", f"must be a number, got {value!r}", field)
            v = float(value)
            if self.finite and not math.isfinite(v):
                raise WireError("not_finite", f"must be finite, got {v!r}", field)
            return v
        if k == "i64":
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise WireError("value", f"must be an integer, got {value!r}", field)
            v = int(value)
            if not -(1 << 63) <= v < (1 << 63):
                raise WireError("value", f"does not fit in int64: {v}", field)
            return v
        if k == "bool":
            if not isinstance(value, (bool, np.bool_)):
                raise WireError("value", f"must be a bool, got {value!r}", field)
            return bool(value)
        if k == "str":
            if not isinstance(value, str):
                raise WireError("value", f"must be a str, got {type(value).__name__}", field)
            if len(value.encode("utf-8")) > self.max_len:
                raise WireError("too_large", f"longer than {self.max_len} bytes", field)
            return value
        if k == "bytes":
            if not isinstance(value, (bytes, bytearray, memoryview)):
                raise WireError("value", f"must be bytes, got {type(value).__name__}", field)
            value = bytes(value)
            if len(value) > self.max_len:
                raise WireError("too_large", f"{len(value)} bytes exceed {self.max_len}", field)
            return value
        if k == "array":
            return self._coerce_array(value, field)
        if k in ("map_f64", "map_i64"):
            if not isinstance(value, dict):
                raise WireError("value", f"must be a dict, got {type(value).__name__}", field)
            if len(value) > self.max_len:
                raise WireError("too_large", f"{len(value)} entries exceed {self.max_len}", field)
            sub = Codec("f64" if k == "map_f64" else "i64", finite=self.finite)
            str_codec = Codec("str", max_len=256)
            return {
                str_codec.coerce(key, f"{field} key"): sub.coerce(v, f"{field}[{key!r}]")
                for key, v in value.items()
            }
        raise AssertionError(f"unknown codec kind {k!r}")

    def _coerce_array(self, value: Any, field: str) -> np.ndarray:
        want = np.dtype(self.dtype)
        arr = np.asarray(value)
        if arr.dtype != want:
            if want.kind == "f" and arr.dtype.kind in "iuf" or arr.size == 0:
                arr = arr.astype(want)
            elif want.kind in "iu" and arr.dtype.kind in "iu":
                cast = arr.astype(want)
                if not np.array_equal(cast, arr):
                    raise WireError("value", f"values do not fit in {want}", field)
                arr = cast
            else:
                raise WireError("dtype", f"must be {want}, got {arr.dtype}", field)
        self.check_shape(arr.shape, field)
        if arr.size > self.max_len:
            raise WireError("too_large", f"{arr.size} elements exceed {self.max_len}", field)
        if self.finite and want.kind == "f" and not np.all(np.isfinite(arr)):
            raise WireError("not_finite", "contains NaN or inf", field)
        if arr.flags.writeable or not arr.flags.c_contiguous:
            arr = np.array(arr, order="C")  # own copy: the caller keeps theirs writeable
            arr.setflags(write=False)
        return arr

    def check_shape(self, shape: tuple[int, ...], field: str) -> None:
        spec = self.shape
        if spec is None:
            return
        if len(shape) != len(spec) or any(s is not None and s != d for s, d in zip(spec, shape)):
            want = "(" + ", ".join("N" if s is None else str(s) for s in spec) + ")"
            raise WireError("shape", f"must have shape {want}, got {tuple(shape)}", field)

    # ------------------------------------------------------------------ bytes
    def write(self, w: Writer, value: Any) -> None:
        k = self.kind
        if k == "f64":
            w.raw(_D.pack(value))
        elif k == "i64":
            w.raw(_Q.pack(value))
        elif k == "bool":
            w.raw(_B.pack(1 if value else 0))
        elif k in ("str", "bytes"):
            b = value.encode("utf-8") if k == "str" else value
            w.raw(_I.pack(len(b)))
            w.raw(b)
        elif k == "array":
            a: np.ndarray = value
            w.raw(
                _B.pack(_DTYPE_CODE[a.dtype.str])
                + _B.pack(a.ndim)
                + struct.pack(f"<{a.ndim}I", *a.shape)
            )
            w.raw(a.tobytes())
        else:
            w.raw(_H.pack(len(value)))
            s = _D if k == "map_f64" else _Q
            for key, v in value.items():
                b = key.encode("utf-8")
                w.raw(_I.pack(len(b)) + b + s.pack(v))

    def read(self, r: Reader, field: str) -> Any:
        k = self.kind
        if k == "f64":
            v = r.unpack(_D, field)
            if self.finite and not math.isfinite(v):
                raise WireError("not_finite", f"must be finite, got {v!r}", field)
            return v
        if k == "i64":
            return r.unpack(_Q, field)
        if k == "bool":
            v = r.unpack(_B, field)
            if v > 1:
                raise WireError("value", f"bool byte must be 0 or 1, got {v}", field)
            return bool(v)
        if k in ("str", "bytes"):
            n = r.unpack(_I, field)
            if n > self.max_len:
                raise WireError("too_large", f"{n} bytes exceed {self.max_len}", field)
            b = bytes(r.take(n, field))
            if k == "bytes":
                return b
            try:
                return b.decode("utf-8")
            except UnicodeDecodeError as e:
                raise WireError("utf8", f"not UTF-8 ({e.reason})", field) from None
        if k == "array":
            return self._read_array(r, field)
        n = r.unpack(_H, field)
        if n > self.max_len:
            raise WireError("too_large", f"{n} entries exceed {self.max_len}", field)
        key_codec = Codec("str", max_len=256)
        val_codec = Codec("f64" if k == "map_f64" else "i64", finite=self.finite)
        out = {}
        for _ in range(n):
            key = key_codec.read(r, f"{field} key")
            out[key] = val_codec.read(r, f"{field}[{key!r}]")
        return out

    def _read_array(self, r: Reader, field: str) -> np.ndarray:
        code = r.unpack(_B, field)
        if code >= len(DTYPES):
            raise WireError("dtype", f"unknown dtype code {code}", field)
        dt = np.dtype(DTYPES[code])
        if dt != np.dtype(self.dtype):
            raise WireError("dtype", f"must be {np.dtype(self.dtype)}, got {dt}", field)
        ndim = r.unpack(_B, field)
        shape = struct.unpack(f"<{ndim}I", r.take(4 * ndim, field))
        self.check_shape(shape, field)
        count = math.prod(shape)
        if count > self.max_len:
            raise WireError("too_large", f"{count} elements exceed {self.max_len}", field)
        data = r.take(count * dt.itemsize, field)
        arr = np.frombuffer(data, dtype=dt).reshape(shape)  # read-only view
        if self.finite and dt.kind == "f" and not np.all(np.isfinite(arr)):
            raise WireError("not_finite", "contains NaN or inf", field)
        return arr


F64 = Codec("f64")
I64 = Codec("i64")
BOOL = Codec("bool")


def STR(max_len: int = 4096) -> Codec:  # noqa: N802 (reads like a type in field specs)
    return Codec("str", max_len=max_len)


def BYTES(max_len: int) -> Codec:  # noqa: N802
    return Codec("bytes", max_len=max_len)


def ARRAY(
    dtype: str, shape: tuple[Optional[int], ...], max_len: int = 1 << 22, finite: bool = True
) -> Codec:  # noqa: N802
    return Codec("array", dtype=np.dtype(dtype).str, shape=shape, max_len=max_len, finite=finite)


MAP_F64 = Codec("map_f64", max_len=256)
MAP_I64 = Codec("map_i64", max_len=256)

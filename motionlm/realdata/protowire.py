"""A small protobuf wire-format reader: enough to decode known messages by field number.

    for num, wt, val in fields(buf, 0, len(buf)):   # val: int (varint / fixed) or (start, end)
        ...
    xs = run_of_fixed(buf, pos, end, tag, dtype)     # repeated fixed-layout sub-messages at once

Wire types: 0 varint, 1 64-bit, 2 length-delimited, 5 32-bit (3/4, groups, are rejected).
Values are returned raw: a varint as an unsigned int (see `signed64` for int32/int64 fields),
fixed 64/32-bit fields as unsigned ints (see `as_double` / `as_float`), a length-delimited
field as the (start, end) byte range of its bytes inside `buf`, so nothing is copied until a
caller decides what the bytes are. Errors raise WireError with the byte offset.

`run_of_fixed` is the fast path for a long repeated field whose sub-messages all have the same
byte layout (a WOMD ObjectState or MapPoint): it reads them with one numpy structured view and
stops at the first one that differs, so the caller can go on with `fields` from there.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator, Mapping
from functools import lru_cache
from typing import Any

import numpy as np

VARINT, I64, LEN, I32 = 0, 1, 2, 5


class WireError(ValueError):
    """Bytes that are not a valid protobuf encoding; the message gives the byte offset."""


def varint(buf: bytes, pos: int) -> tuple[int, int]:
    """(value, next position) of the varint at `pos` (at most 10 bytes)."""
    try:
        b = buf[pos]
        if b < 0x80:
            return b, pos + 1
        result = b & 0x7F
        shift = 7
        p = pos + 1
        while True:
            b = buf[p]
            p += 1
            result |= (b & 0x7F) << shift
            if b < 0x80:
                return result, p
            shift += 7
            if shift >= 70:
                raise WireError(f"varint longer than 10 bytes at byte {pos}")
    except IndexError:
        raise WireError(f"varint runs past the end of the message at byte {pos}") from None


def signed64(v: int) -> int:
    """A varint read as int64 / int32 (two's complement; negative int32 are sign-extended)."""
    return v - (1 << 64) if v >= 1 << 63 else v


def zigzag(v: int) -> int:
    """A sint32 / sint64 varint."""
    return (v >> 1) ^ -(v & 1)


_D = struct.Struct("<d")
_F = struct.Struct("<f")
_Q = struct.Struct("<Q")
_I = struct.Struct("<I")


def as_double(v: int) -> float:
    return _D.unpack(_Q.pack(v))[0]


def as_float(v: int) -> float:
    return _F.unpack(_I.pack(v))[0]


def field_at(buf: bytes, pos: int, end: int) -> tuple[int, int, int | tuple[int, int], int]:
    """(field number, wire type, value, next position) of the one field that starts at `pos`."""
    at = pos
    key, pos = varint(buf, pos)
    num, wt = key >> 3, key & 7
    if num == 0:
        raise WireError(f"field number 0 at byte {at}")
    if wt == VARINT:
        val, pos = varint(buf, pos)
        if pos > end:
            raise WireError(f"field {num} at byte {at}: varint runs past the end of the message")
        return num, wt, val, pos
    if wt == LEN:
        n, pos = varint(buf, pos)
        if pos + n > end:
            raise WireError(
                f"field {num} at byte {at}: {n} bytes run past the end of the message (byte {end})"
            )
        return num, wt, (pos, pos + n), pos + n
    if wt == I64:
        if pos + 8 > end:
            raise WireError(f"field {num} at byte {at}: 64-bit value runs past the end")
        return num, wt, _Q.unpack_from(buf, pos)[0], pos + 8
    if wt == I32:
        if pos + 4 > end:
            raise WireError(f"field {num} at byte {at}: 32-bit value runs past the end")
        return num, wt, _I.unpack_from(buf, pos)[0], pos + 4
    raise WireError(f"field {num} at byte {at}: unsupported wire type {wt}")


def fields(buf: bytes, start: int, end: int) -> Iterator[tuple[int, int, int | tuple[int, int]]]:
    """(field number, wire type, value) of every field in buf[start:end], in order."""
    pos = start
    while pos < end:
        num, wt, val, pos = field_at(buf, pos, end)
        yield num, wt, val


def packed_varints(buf: bytes, start: int, end: int) -> list[int]:
    """The values of a packed repeated varint field whose bytes are buf[start:end]."""
    out = []
    pos = start
    while pos < end:
        v, pos = varint(buf, pos)
        out.append(v)
    if pos != end:
        raise WireError(f"packed varints run past the end of their field (byte {end})")
    return out


def repeated_varints(wt: int, val: int | tuple[int, int], buf: bytes) -> list[int]:
    """A repeated varint field's values from one occurrence, packed (LEN) or not (VARINT)."""
    if wt == VARINT:
        return [val]  # type: ignore[list-item]
    if wt == LEN:
        a, b = val  # type: ignore[misc]
        return packed_varints(buf, a, b)
    raise WireError(f"a repeated varint field has wire type {wt}")


def fixed_layout_dtype(outer_tag: int, inner: list[tuple[int, str]]) -> tuple[np.dtype, bytes]:
    """The numpy dtype of one length-delimited sub-message of field `outer_tag` (its field
    number) whose fields `inner` = [(field number, "d" | "f" | "b")] (double, float, bool as
    a one-byte varint) are all present, in that order; and the expected tag bytes.

    Returns (dtype, template): dtype has fields "_k" (outer key byte), "_n" (length byte) and
    then "_tN" / "fN" per inner field; template is the bytes that every tag/length position
    must hold (checked by `run_of_fixed`)."""
    names, formats = ["_k", "_n"], ["u1", "u1"]
    body = 0
    for num, kind in inner:
        if num >= 16:
            raise ValueError("fixed layouts need one-byte tags (field numbers < 16)")
        fmt = {"d": "<f8", "f": "<f4", "b": "u1"}[kind]
        names += [f"_t{num}", f"f{num}"]
        formats += ["u1", fmt]
        body += 1 + {"d": 8, "f": 4, "b": 1}[kind]
    if body >= 128 or outer_tag >= 16:
        raise ValueError("fixed layouts need a one-byte length and outer tag")
    dtype = np.dtype({"names": names, "formats": formats})  # packed: no alignment padding
    wt = {"d": I64, "f": I32, "b": VARINT}
    tags = [(outer_tag << 3) | LEN, body] + [(num << 3) | wt[kind] for num, kind in inner]
    return dtype, bytes(tags)


def run_of_fixed(buf: bytes, pos: int, end: int, dtype: np.dtype, template: bytes) -> np.ndarray:
    """The longest run of fixed-layout records (see `fixed_layout_dtype`) starting at `pos`,
    as a structured array (R,); R = 0 if the first one differs. A bool field must be 0 or 1."""
    size = dtype.itemsize
    count = (end - pos) // size
    if count <= 0:
        return np.zeros(0, dtype)
    raw = np.frombuffer(buf, np.uint8, count=count * size, offset=pos).reshape(count, size)
    ok = (raw[:, list(tag_columns(dtype))] == np.frombuffer(template, np.uint8)).all(axis=1)
    for col in _bool_columns(dtype):
        ok &= raw[:, col] <= 1
    bad = np.flatnonzero(~ok)
    n = int(bad[0]) if bad.size else count
    return np.frombuffer(buf, dtype, count=n, offset=pos) if n else np.zeros(0, dtype)


@lru_cache(maxsize=32)
def tag_columns(dtype: np.dtype) -> tuple[int, ...]:
    """Byte positions of the tag / length bytes in a `fixed_layout_dtype` record."""
    fields: Mapping[str, Any] = dtype.fields or {}
    return tuple(fields[n][1] for n in fields if n.startswith("_"))


@lru_cache(maxsize=32)
def _bool_columns(dtype: np.dtype) -> tuple[int, ...]:
    fields: Mapping[str, Any] = dtype.fields or {}
    return tuple(fields[n][1] for n in fields if n.startswith("f") and fields[n][0] == np.uint8)

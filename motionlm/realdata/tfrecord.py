"""TFRecord framing without TensorFlow: find the records of a file, read one, check its CRCs.

    records = scan("training.tfrecord-00000-of-01000")    # [(offset, length)], headers only
    payload = read_payload(path, *records[0])              # bytes, CRC-32C checked

A TFRecord file is a sequence of records, each

    uint64 little-endian  length
    uint32                masked CRC-32C of the 8 length bytes
    bytes[length]         payload
    uint32                masked CRC-32C of the payload

with masked(crc) = ((crc >> 15) | (crc << 17)) + 0xa282ead8 (mod 2^32). `offset` is the byte
offset of a record's header, `length` its payload size.

CRC-32C (Castagnoli, reflected polynomial 0x82f63b78) is computed here with numpy, as no
C implementation ships with Python: a payload is cut into equal chunks whose CRCs are computed
side by side (one numpy step per 4 bytes of chunk, over all chunks at once, through 16-bit tables), then combined
pairwise in a tree with the "advance over n zero bytes" operator, which is linear (a 32x32
bit matrix, applied through four 256-entry tables). Short inputs use a plain table loop.
"""

from __future__ import annotations

import os
import struct
import sys
from functools import lru_cache

import numpy as np

from motionlm.realdata import RealDataError

POLY = 0x82F63B78  # CRC-32C, reflected
MASK_DELTA = 0xA282EAD8
HEADER_BYTES = 12  # uint64 length + uint32 masked CRC
FOOTER_BYTES = 4  # uint32 masked CRC of the payload

_CHUNK = 128  # bytes per chunk of the parallel CRC (a multiple of 4)
_SMALL = 2048  # inputs shorter than this use the plain table loop


def _byte_table() -> np.ndarray:
    """(256,) uint32: the CRC state after one byte, for state 0 and byte value i."""
    t = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        t = np.where(t & 1, (t >> 1) ^ np.uint32(POLY), t >> 1).astype(np.uint32)
    return t


_T0 = _byte_table()
# Slicing-by-4 tables: _TS[k][i] = the state after byte i followed by k zero bytes.
_TS = [_T0]
for _k in range(3):
    _TS.append((_TS[-1] >> 8) ^ _T0[_TS[-1] & 0xFF])
_T0_LIST = [int(v) for v in _T0]
# A 4-byte step through 16-bit halves of the state: the low half is bytes 0-1 of the word
# (followed by two more bytes), the high half bytes 2-3.
_I16 = np.arange(65536, dtype=np.uint32)
_LO16 = _TS[3][_I16 & 0xFF] ^ _TS[2][_I16 >> 8]
_HI16 = _TS[1][_I16 & 0xFF] ^ _TS[0][_I16 >> 8]


def _raw_small(data: bytes, state: int) -> int:
    """The CRC state after `data` from `state` (no final xor): one table lookup per byte."""
    t = _T0_LIST
    for b in data:
        state = t[(state ^ b) & 0xFF] ^ (state >> 8)
    return state


def _apply(cols: list[int], v: int) -> int:
    """Apply the GF(2) 32x32 matrix with columns `cols` (images of bit j) to v."""
    out = 0
    j = 0
    while v:
        if v & 1:
            out ^= cols[j]
        v >>= 1
        j += 1
    return out


@lru_cache(maxsize=64)
def _zeros_cols(nbytes: int) -> tuple[int, ...]:
    """Columns of the operator "advance the state over `nbytes` zero bytes"."""
    if nbytes == 1:
        return tuple(_raw_small(b"\0", 1 << j) for j in range(32))
    half = _zeros_cols(nbytes // 2)
    sq = [_apply(list(half), c) for c in half]  # half o half
    if nbytes % 2:
        one = _zeros_cols(1)
        sq = [_apply(list(one), c) for c in sq]
    return tuple(sq)


@lru_cache(maxsize=64)
def _zeros_tables(nbytes: int) -> np.ndarray:
    """(4, 256) uint32: the zero-advance operator split by state byte (XOR of four lookups)."""
    cols = _zeros_cols(nbytes)
    out = np.zeros((4, 256), np.uint32)
    for p in range(4):
        t = np.zeros(1, np.uint32)
        for j in range(8):
            t = np.concatenate([t, t ^ np.uint32(cols[8 * p + j])])
        out[p] = t
    return out


def _advance(states: np.ndarray, nbytes: int) -> np.ndarray:
    z = _zeros_tables(nbytes)
    return (
        z[0][states & 0xFF]
        ^ z[1][(states >> 8) & 0xFF]
        ^ z[2][(states >> 16) & 0xFF]
        ^ z[3][states >> 24]
    )


def _raw_parallel(data: bytes) -> int:
    """The CRC state after `data` from state 0 (no final xor), chunks computed side by side.

    Zero bytes fed to state 0 leave it 0, so the input is padded with zeros at the *front* to
    a whole number of chunks (and an even number at every tree level) without changing it.
    Each step xors the next 4-byte word into every chunk's state and maps the state through
    two 65536-entry tables indexed by its 16-bit halves (read through a uint16 view)."""
    n = len(data)
    k = -(-n // _CHUNK)
    buf = np.zeros(k * _CHUNK, np.uint8)
    buf[k * _CHUNK - n :] = np.frombuffer(data, np.uint8)
    words = np.ascontiguousarray(buf.view("<u4").reshape(k, _CHUNK // 4).T)  # (W, K)
    s = np.zeros(k, np.uint32)  # (K,) chunk states
    halves = s.view(np.uint16).reshape(k, 2)
    lo, hi = (
        (halves[:, 0], halves[:, 1]) if sys.byteorder == "little" else (halves[:, 1], halves[:, 0])
    )
    a = np.empty(k, np.uint32)
    b = np.empty(k, np.uint32)
    for w in words:
        np.bitwise_xor(s, w, out=s)
        _HI16.take(hi, out=a)
        _LO16.take(lo, out=b)
        np.bitwise_xor(a, b, out=s)
    span = _CHUNK
    while len(s) > 1:
        if len(s) % 2:
            s = np.concatenate([np.zeros(1, np.uint32), s])
        s = _advance(s[0::2], span) ^ s[1::2]
        span *= 2
    return int(s[0])


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli) of `data`: crc32c(b"123456789") == 0xE3069283."""
    data = bytes(data)
    if len(data) < _SMALL:
        return _raw_small(data, 0xFFFFFFFF) ^ 0xFFFFFFFF
    # A start state S equals start state 0 with S xored into the first 4 bytes (reflected CRC).
    head = bytes(b ^ 0xFF for b in data[:4])
    return _raw_parallel(head + data[4:]) ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    """The TFRecord checksum: CRC-32C rotated right by 15 bits plus a constant (mod 2^32)."""
    c = crc32c(data)
    return ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + MASK_DELTA) & 0xFFFFFFFF


def _where(path: str, index: int | None, offset: int) -> str:
    rec = f" record {index}" if index is not None else ""
    return f"{path}{rec} (byte offset {offset})"


def scan(path: str | os.PathLike) -> list[tuple[int, int]]:
    """[(offset, length)] of every record of a TFRecord file: reads headers only, seeking past
    the payloads. The header CRC is checked; a truncated file or a length that runs past the
    end raises RealDataError naming the file, the record number and the byte offset."""
    p = os.fspath(path)
    try:
        size = os.path.getsize(p)
        f = open(p, "rb")  # closed by the with below
    except OSError as e:
        raise RealDataError(f"{p}: cannot read the TFRecord file: {e.strerror or e}") from e
    out: list[tuple[int, int]] = []
    with f:
        offset = 0
        while offset < size:
            where = _where(p, len(out), offset)
            if size - offset < HEADER_BYTES:
                raise RealDataError(
                    f"{where}: truncated TFRecord file: {size - offset} bytes left, "
                    f"a record header needs {HEADER_BYTES}"
                )
            f.seek(offset)
            head = f.read(HEADER_BYTES)
            if len(head) != HEADER_BYTES:
                raise RealDataError(f"{where}: truncated TFRecord file while reading a header")
            (length,) = struct.unpack_from("<Q", head, 0)
            (want,) = struct.unpack_from("<I", head, 8)
            if masked_crc32c(head[:8]) != want:
                raise RealDataError(
                    f"{where}: the length header's CRC does not match (a corrupt file, or not "
                    "a TFRecord file)"
                )
            end = offset + HEADER_BYTES + length + FOOTER_BYTES
            if end > size:
                raise RealDataError(
                    f"{where}: truncated TFRecord file: the record needs {length} payload bytes "
                    f"and a checksum up to byte {end}, the file has {size}"
                )
            out.append((offset, int(length)))
            offset = end
    return out


def read_payload(
    path: str | os.PathLike,
    offset: int,
    length: int,
    check_crc: bool = True,
    index: int | None = None,
) -> bytes:
    """The payload of the record whose header is at `offset` (as `scan` found it). Its length
    header must still say `length`; with `check_crc` the payload CRC-32C is checked (a mismatch
    raises RealDataError naming the file, the record `index` when given, and the offset).
    `check_crc=False` only skips the payload CRC (the header is always checked)."""
    p = os.fspath(path)
    where = _where(p, index, offset)
    try:
        with open(p, "rb") as f:
            f.seek(offset)
            raw = f.read(HEADER_BYTES + length + FOOTER_BYTES)
    except OSError as e:
        raise RealDataError(f"{where}: cannot read the record: {e.strerror or e}") from e
    if len(raw) != HEADER_BYTES + length + FOOTER_BYTES:
        raise RealDataError(
            f"{where}: truncated TFRecord file: {len(raw)} of "
            f"{HEADER_BYTES + length + FOOTER_BYTES} record bytes present"
        )
    (got_len,) = struct.unpack_from("<Q", raw, 0)
    (head_crc,) = struct.unpack_from("<I", raw, 8)
    if got_len != length or masked_crc32c(raw[:8]) != head_crc:
        raise RealDataError(
            f"{where}: the record header changed or is corrupt (length {got_len}, "
            f"expected {length})"
        )
    payload = raw[HEADER_BYTES : HEADER_BYTES + length]
    if check_crc:
        (want,) = struct.unpack_from("<I", raw, HEADER_BYTES + length)
        if masked_crc32c(payload) != want:
            raise RealDataError(
                f"{where}: payload CRC-32C mismatch ({length} bytes): the record is corrupt"
            )
    return payload

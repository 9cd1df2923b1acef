"""Binary CPM formats: request masks, FLOAT32 and COMPACT cell evidence, strict decoders."""

from __future__ import annotations

import lzma
import math
import struct
import zlib
from enum import IntEnum
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from gevbev_core.data.types import F32
from gevbev_core.errors import CpmDecodeError

__all__ = [
    "COMPACT_REL_ERROR",
    "MaskEncoding",
    "compact_error_bound",
    "compact_roundtrip",
    "decode_compact",
    "decode_float32",
    "decode_request_mask",
    "decompress_exact",
    "encode_compact",
    "encode_float32",
    "encode_request_mask",
    "paper_bytes",
    "validate_float32",
]

BoolA = NDArray[np.bool_]
U32 = NDArray[np.uint32]
Compressor = Literal["zlib", "lzma", "none"]

MAGIC = b"GV"
VERSION = 1
FORMAT_FLOAT32, FORMAT_COMPACT = 0, 1
_F32_HEAD = struct.Struct("<2sBBI")  # magic, version, format, K
_CMP_HEAD = struct.Struct("<2sBBBIIf")  # magic, version, format, flags, R, K, e_max
_COMPRESSORS: dict[str, int] = {"none": 0, "zlib": 1, "lzma": 2}
_FLAG_16BIT, _FLAG_DELTA = 4, 8
_FLAGS_KNOWN = 3 | _FLAG_16BIT | _FLAG_DELTA
# Log-quantiser: code c in 1..L stands for e_max * exp((c - L) * step); 0 stands for 0.
# The codes span e_max * 2**-20 .. e_max (six decades below the message's largest evidence).
DYNAMIC_RANGE_LOG2 = 20
_LEVELS = {8: 255, 16: 65535}
# zlib level 1 on a GevBEV-like frame (benchmarks/bench_cpm.py): output 2.8 % larger than
# level 4 and 4.6 % larger than level 9; compression 1.3x faster than 4 and 16x faster than 9.
ZLIB_LEVEL = 1
_LZMA_FILTERS = [{"id": lzma.FILTER_LZMA2, "preset": 6, "dict_size": 1 << 16}]


def _step(bits: int) -> float:
    return DYNAMIC_RANGE_LOG2 * math.log(2.0) / (_LEVELS[bits] - 1)


def compact_error_bound(bits: int = 8) -> float:
    """Relative error bound of the COMPACT quantiser above its floor (see encode_compact)."""
    return math.expm1(_step(bits) / 2)


#: Relative error bound of the default 8-bit COMPACT encoding (about 2.8 %).
COMPACT_REL_ERROR = compact_error_bound(8)


class MaskEncoding(IntEnum):
    """Request mask byte formats; values equal CpmRequest.MASK_*."""

    PACKED = 0  # numpy.packbits(mask, bitorder="little"), ceil(N / 8) bytes
    ZLIB = 1  # zlib.compress(PACKED bytes)


def paper_bytes(num_cells: int) -> int:
    """The paper's CPM size: 8 bytes per shared cell (two float32), positions not counted."""
    return 8 * int(num_cells)


def _fail(where: str, what: str) -> CpmDecodeError:
    return CpmDecodeError(f"{where}: {what}; the message is corrupt or not for this request")


def _check_cells_evidence(cells: U32, evidence: F32, where: str) -> None:
    if cells.ndim != 1 or evidence.shape != (cells.shape[0], 2):
        raise ValueError(
            f"{where}: need cells [K] and evidence [K, 2], got {cells.shape}, {evidence.shape}"
        )
    if not np.all(np.isfinite(evidence)) or np.any(evidence < 0):
        raise ValueError(f"{where}: evidence must be finite and >= 0")
    if np.any(np.diff(cells.astype(np.int64)) <= 0):
        raise ValueError(f"{where}: cells must strictly increase")


def _check_decoded(cells: U32, evidence: F32, num_grid_cells: int, where: str) -> None:
    if np.any(np.diff(cells.astype(np.int64)) <= 0):
        raise _fail(where, "cell indices do not strictly increase")
    if cells.size and int(cells[-1]) >= num_grid_cells:
        raise _fail(where, f"cell index {int(cells[-1])} outside the grid of {num_grid_cells}")
    if not np.all(np.isfinite(evidence)):
        raise _fail(where, "evidence is NaN or infinite")
    if np.any(evidence < 0):
        raise _fail(where, "evidence is negative")


def validate_float32(
    cell_index: NDArray[np.integer], evidence: NDArray[np.floating], *, num_grid_cells: int
) -> tuple[U32, F32]:
    """Checked (cells uint32[K], evidence float32[K, 2]) from a received CellEvidence's
    FLOAT32 arrays (cell_index [K], evidence [K * 2] or [K, 2]); CpmDecodeError if invalid."""
    where = "CellEvidence (FLOAT32)"
    cells = np.asarray(cell_index)
    ev = np.asarray(evidence)
    if not np.issubdtype(cells.dtype, np.integer):
        raise _fail(where, f"cell_index has dtype {cells.dtype}, need uint32")
    if cells.ndim != 1 or ev.size != 2 * cells.size:
        raise _fail(where, f"{cells.size} cell indices but {ev.size} evidence values (need 2 K)")
    if cells.size and (int(cells.min()) < 0 or int(cells.max()) >= 2**32):
        raise _fail(where, "cell indices do not fit uint32")
    out = cells.astype(np.uint32), ev.astype(np.float32).reshape(cells.size, 2)
    _check_decoded(*out, num_grid_cells, where)
    return out


def encode_float32(cells: U32, evidence: F32) -> bytes:
    """FLOAT32 format, exact: 8-byte header, cells uint32[K] LE, evidence float32[K, 2] LE.

    cells: request-grid indices, strictly increasing; evidence finite, >= 0. 8 + 12 K bytes.
    """
    cells = np.asarray(cells)
    evidence = np.asarray(evidence)
    _check_cells_evidence(cells, evidence, "encode_float32")
    head = _F32_HEAD.pack(MAGIC, VERSION, FORMAT_FLOAT32, cells.shape[0])
    return head + cells.astype("<u4").tobytes() + evidence.astype("<f4").tobytes()


def _parse_head(data: bytes, head: struct.Struct, fmt: int, where: str) -> tuple[int, ...]:
    if len(data) < head.size:
        raise _fail(where, f"{len(data)} bytes, shorter than the {head.size}-byte header")
    fields = head.unpack_from(data)
    if fields[0] != MAGIC:
        raise _fail(where, f"magic {fields[0]!r} is not {MAGIC!r}")
    if fields[1] != VERSION:
        raise _fail(where, f"version {fields[1]} unsupported (this decoder reads {VERSION})")
    if fields[2] != fmt:
        raise _fail(where, f"format byte {fields[2]} is not {fmt}")
    return tuple(fields[3:])


def decode_float32(data: bytes, *, num_grid_cells: int) -> tuple[U32, F32]:
    """Inverse of encode_float32: (cells uint32[K], evidence float32[K, 2]), validated."""
    where = "decode_float32"
    (k,) = _parse_head(bytes(data[: _F32_HEAD.size]), _F32_HEAD, FORMAT_FLOAT32, where)
    if len(data) != _F32_HEAD.size + 12 * k:
        raise _fail(where, f"{len(data)} bytes, expected {_F32_HEAD.size + 12 * k} for K = {k}")
    buf = memoryview(data)[_F32_HEAD.size :]
    cells = np.frombuffer(buf[: 4 * k], "<u4").astype(np.uint32)
    evidence = np.frombuffer(buf[4 * k :], "<f4").astype(np.float32).reshape(k, 2)
    _check_decoded(cells, evidence, num_grid_cells, where)
    return cells, evidence


def _quantise(evidence: F32, bits: int) -> tuple[NDArray[np.uint16], float]:
    e_max = float(np.float32(evidence.max())) if evidence.size else 0.0
    if e_max == 0:
        return np.zeros(evidence.shape, np.uint16), e_max
    levels, step = _LEVELS[bits], _step(bits)
    with np.errstate(divide="ignore"):  # log(0) = -inf: clipped to code 0
        c = np.log(evidence.astype(np.float64) / e_max)
    c /= step
    np.rint(c, out=c)
    c += levels
    return np.clip(c, 0, levels).astype(np.uint16), e_max


def _dequantise(codes: NDArray[np.uint16], e_max: float, bits: int) -> F32:
    levels = _LEVELS[bits]
    if codes.size > levels + 1:
        # More codes than code values: decode every value once, then look the codes up.
        return _dequantise(np.arange(levels + 1, dtype=np.uint16), e_max, bits)[codes]
    out = e_max * np.exp((codes.astype(np.float64) - levels) * _step(bits))
    return np.where(codes > 0, out, 0.0).astype(np.float32)


def _compress(raw: bytes, compressor: str) -> bytes:
    if compressor == "zlib":
        return zlib.compress(raw, ZLIB_LEVEL)
    if compressor == "lzma":
        return lzma.compress(raw, format=lzma.FORMAT_RAW, filters=_LZMA_FILTERS)
    return raw


def decompress_exact(payload: bytes, compressor: int, raw_len: int, where: str) -> bytes:
    """The raw_len bytes of payload (compressor 0 none, 1 zlib, 2 lzma), else CpmDecodeError
    naming `where`. At most raw_len + 1 bytes are inflated: a bomb is cut off, never held in
    memory."""
    try:
        if compressor == 0:
            out, rest = payload, b""
        elif compressor == 1:
            dz = zlib.decompressobj()
            out = dz.decompress(payload, raw_len + 1)
            if not dz.eof:
                raise _fail(where, "zlib stream too long for the request or truncated")
            rest = dz.unused_data
        else:
            dl = lzma.LZMADecompressor(format=lzma.FORMAT_RAW, filters=_LZMA_FILTERS)
            out = dl.decompress(payload, raw_len + 1)
            if not dl.eof:
                raise _fail(where, "lzma stream too long for the request or truncated")
            rest = dl.unused_data
    except (zlib.error, lzma.LZMAError) as exc:
        raise _fail(where, f"payload does not decompress ({exc})") from None
    if len(out) != raw_len or rest:
        raise _fail(
            where,
            f"payload holds {len(out)} bytes (+{len(rest)} trailing), "
            f"expected {raw_len} from the header",
        )
    return out


def _layout(codes: NDArray[np.uint16], bits: int, delta: bool) -> bytes:
    planes = np.ascontiguousarray(codes.T)  # [2, K]: all e_fg codes, then all e_bg codes
    if delta and planes.shape[1]:
        # Differences wrap modulo 2**16 (and 2**8 once cast); decoding's cumsum wraps alike.
        planes = np.concatenate([planes[:, :1], np.diff(planes, axis=1)], axis=1)
    if bits == 8:
        return planes.astype(np.uint8).tobytes()
    b = planes.astype("<u2").view(np.uint8).reshape(2, -1, 2)
    return b[:, :, 1].tobytes() + b[:, :, 0].tobytes()  # high bytes, then low bytes


def _unlayout(raw: bytes, k: int, bits: int, delta: bool) -> NDArray[np.uint16]:
    planes: NDArray[np.uint16]
    if bits == 8:
        planes = np.frombuffer(raw, np.uint8).reshape(2, k).astype(np.uint16)
    else:
        b = np.frombuffer(raw, np.uint8).reshape(2, 2, k).astype(np.uint16)  # [hi/lo, class, K]
        planes = (b[0] * 256 + b[1]).astype(np.uint16)
    if delta:
        planes = np.cumsum(planes, axis=1, dtype=np.uint16)
        if bits == 8:
            planes &= 0xFF
    return np.ascontiguousarray(planes.T)


def encode_compact(
    request_mask: BoolA,
    cells: U32,
    evidence: F32,
    *,
    bits: int = 8,
    delta: bool | None = True,
    compressor: Compressor = "zlib",
) -> bytes:
    """COMPACT format: the answered cells as one bit per REQUESTED cell, log-quantised evidence.

    request_mask: bool[N] the ego's request of this layer (the ego knows it, so positions cost
    R / 8 bytes, R = requested cells); cells: uint32[K] answered cells, a subset of the
    request, strictly increasing; evidence: float32[K, 2], finite, >= 0.
    Layout: 17-byte header (magic "GV", version, format 1, flags, R, K, e_max float32), then
    compressor(bitmap ceil(R / 8) bytes | e_fg codes [K] | e_bg codes [K]), codes of `bits`
    (8 or 16) bits, delta-coded along the cells or not (delta None: whichever is smaller,
    one more compression), the 16-bit codes byte-split (high bytes first).
    Quantisation, e_max = the layer's largest evidence (shared by both classes, so the
    order of e_fg and e_bg is never inverted: e1 <= e2 gives d(e1) <= d(e2)):
      |d(e) - e| <= compact_error_bound(bits) * e  for e >= e_max * 2**-20
                                                   (8 bits: 2.77 %, 16 bits: 0.0106 %),
      |d(e) - e| <  e_max * 2**-20                 below (decoded as 0 or e_max * 2**-20),
    d(0) = 0 and d(e) <= e_max. COMPACT_REL_ERROR is the 8-bit relative bound.
    """
    cells = np.asarray(cells)
    evidence = np.asarray(evidence, np.float32)
    _check_cells_evidence(cells, evidence, "encode_compact")
    if bits not in _LEVELS or compressor not in _COMPRESSORS:
        raise ValueError(
            f"encode_compact: bits {bits} not in (8, 16) or compressor "
            f"{compressor!r} not in {sorted(_COMPRESSORS)}"
        )
    request_mask = np.asarray(request_mask, bool)
    if cells.size and int(cells[-1]) >= request_mask.size:
        raise ValueError(f"encode_compact: cell {int(cells[-1])} outside the request mask")
    answered = np.zeros(request_mask.size, bool)
    answered[cells] = True
    if np.any(answered & ~request_mask):
        raise ValueError("encode_compact: cells must be a subset of the request mask")
    bitmap = answered[request_mask]
    codes, e_max = _quantise(evidence, bits)
    packed = np.packbits(bitmap, bitorder="little").tobytes()
    best = b""
    for d in (False, True) if delta is None else (delta,):
        flags = _COMPRESSORS[compressor] | (_FLAG_16BIT if bits == 16 else 0)
        flags |= _FLAG_DELTA if d else 0
        head = _CMP_HEAD.pack(
            MAGIC, VERSION, FORMAT_COMPACT, flags, bitmap.size, cells.size, e_max
        )
        data = head + _compress(packed + _layout(codes, bits, d), compressor)
        if not best or len(data) < len(best):
            best = data
    return best


def decode_compact(data: bytes, request_mask: BoolA) -> tuple[U32, F32]:
    """Inverse of encode_compact given the same request: (cells uint32[K], evidence [K, 2]).

    Evidence comes back quantised (bounds in encode_compact). Raises CpmDecodeError on any
    inconsistency; memory stays bounded by what the request allows.
    """
    where = "decode_compact"
    data = bytes(data)
    flags, r, k, e_max = _parse_head(data, _CMP_HEAD, FORMAT_COMPACT, where)
    req = np.flatnonzero(request_mask)
    if flags & ~_FLAGS_KNOWN or (flags & 3) == 3:
        raise _fail(where, f"unknown flags 0x{flags:02x}")
    if r != req.size:
        raise _fail(where, f"bitmap over {r} cells but the request has {req.size}")
    if k > r:
        raise _fail(where, f"{k} answered cells exceed the {r} requested")
    if not math.isfinite(e_max) or e_max < 0:
        raise _fail(where, f"e_max {e_max} is not a finite value >= 0")
    bits = 16 if flags & _FLAG_16BIT else 8
    nmap = (r + 7) // 8
    raw = decompress_exact(data[_CMP_HEAD.size :], flags & 3, nmap + 2 * k * bits // 8, where)
    bitmap = np.unpackbits(np.frombuffer(raw[:nmap], np.uint8), bitorder="little")
    if np.any(bitmap[r:]):
        raise _fail(where, "bitmap padding bits are set")
    answered = bitmap[:r].astype(bool)
    if int(answered.sum()) != k:
        raise _fail(where, f"bitmap marks {int(answered.sum())} cells, header says {k}")
    codes = _unlayout(raw[nmap:], k, bits, bool(flags & _FLAG_DELTA))
    if e_max == 0 and np.any(codes):
        raise _fail(where, "non-zero evidence codes with e_max = 0")
    return req[answered].astype(np.uint32), _dequantise(codes, e_max, bits)


def compact_roundtrip(request_mask: BoolA, cells: U32, evidence: F32, *, bits: int = 8) -> F32:
    """Evidence float32[K, 2] as the ego decodes it from COMPACT: measures quantisation cost."""
    return decode_compact(encode_compact(request_mask, cells, evidence, bits=bits), request_mask)[
        1
    ]


def encode_request_mask(
    mask: BoolA, encoding: MaskEncoding | None = None
) -> tuple[MaskEncoding, bytes]:
    """(encoding, bytes) of a request mask bool[N]; encoding None picks the smaller one."""
    packed = np.packbits(np.asarray(mask, bool), bitorder="little").tobytes()
    if encoding is None:
        z = zlib.compress(packed, 6)
        return (MaskEncoding.ZLIB, z) if len(z) < len(packed) else (MaskEncoding.PACKED, packed)
    if encoding == MaskEncoding.ZLIB:
        return MaskEncoding.ZLIB, zlib.compress(packed, 6)
    return MaskEncoding.PACKED, packed


def decode_request_mask(data: bytes, num_cells: int, encoding: int) -> BoolA:
    """bool[num_cells] from CpmRequest mask bytes (MASK_PACKED or MASK_ZLIB), validated."""
    where = "decode_request_mask"
    nbytes = (num_cells + 7) // 8
    if encoding == MaskEncoding.ZLIB:
        data = decompress_exact(bytes(data), 1, nbytes, where)
    elif encoding != MaskEncoding.PACKED:
        raise _fail(where, f"mask_encoding {encoding} is neither MASK_PACKED nor MASK_ZLIB")
    if len(data) != nbytes:
        raise _fail(where, f"{len(data)} mask bytes, expected {nbytes} for {num_cells} cells")
    bits = np.unpackbits(np.frombuffer(bytes(data), np.uint8), bitorder="little")
    if np.any(bits[num_cells:]):
        raise _fail(where, "mask padding bits are set")
    return bits[:num_cells].astype(bool)

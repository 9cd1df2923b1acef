"""Round trips, quantisation bounds and adversarial input for the CPM byte formats."""

from __future__ import annotations

import math
import struct
import tracemalloc
import zlib

import numpy as np
import pytest

from gevbev_core.cpm.encoding import (
    COMPACT_REL_ERROR,
    MaskEncoding,
    compact_error_bound,
    compact_roundtrip,
    decode_compact,
    decode_float32,
    decode_request_mask,
    encode_compact,
    encode_float32,
    encode_request_mask,
    paper_bytes,
    validate_float32,
)
from gevbev_core.errors import CpmDecodeError
from tests.gevbev_core.cpm.fields import plausible_layer

N = 250 * 250


def random_case(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random request over n cells, a random subset answered, log-uniform evidence."""
    kind = rng.integers(6)
    if kind == 0:
        req = np.zeros(n, bool)
    elif kind == 1:
        req = np.ones(n, bool)
    elif kind == 2:
        req = np.zeros(n, bool)
        req[rng.integers(n)] = True
    elif kind == 3:
        req = np.zeros(n, bool)
        req[[0, n - 1]] = True
    else:
        req = rng.random(n) < rng.random()
    idx = np.flatnonzero(req)
    take = rng.random(idx.size) < rng.choice([0.0, 0.5, 1.0])
    cells = idx[take].astype(np.uint32)
    ev = (10.0 ** rng.uniform(-9, 4, (cells.size, 2))).astype(np.float32)
    ev[rng.random(ev.shape) < 0.2] = 0.0
    return req, cells, ev


def test_paper_bytes() -> None:
    assert paper_bytes(0) == 0
    assert paper_bytes(6_500) == 52_000  # the paper's 52 KB road figure is 6,500 cells


def test_float32_roundtrip_exact() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        n = int(rng.integers(1, 3000))
        _, cells, ev = random_case(rng, n)
        data = encode_float32(cells, ev)
        assert len(data) == 8 + 12 * cells.size
        c2, e2 = decode_float32(data, num_grid_cells=n)
        assert c2.dtype == np.uint32 and e2.dtype == np.float32
        np.testing.assert_array_equal(c2, cells)
        np.testing.assert_array_equal(e2, ev)


def test_float32_last_cell_and_empty() -> None:
    c, e = decode_float32(
        encode_float32(np.array([N - 1], np.uint32), np.ones((1, 2), np.float32)), num_grid_cells=N
    )
    assert c.tolist() == [N - 1]
    c, e = decode_float32(
        encode_float32(np.zeros(0, np.uint32), np.zeros((0, 2), np.float32)), num_grid_cells=N
    )
    assert c.shape == (0,) and e.shape == (0, 2)


@pytest.mark.parametrize("bits", [8, 16])
@pytest.mark.parametrize("compressor", ["zlib", "lzma", "none"])
@pytest.mark.parametrize("delta", [True, False, None])
def test_compact_roundtrip(bits: int, compressor: str, delta: bool | None) -> None:
    rng = np.random.default_rng(bits + len(compressor) + (delta is True))
    for _ in range(40):
        n = int(rng.integers(1, 2000))
        req, cells, ev = random_case(rng, n)
        data = encode_compact(req, cells, ev, bits=bits, delta=delta, compressor=compressor)  # type: ignore[arg-type]
        c2, e2 = decode_compact(data, req)
        np.testing.assert_array_equal(c2, cells)
        check_bound(ev, e2, bits)


def check_bound(ev: np.ndarray, dec: np.ndarray, bits: int) -> None:
    """The documented bound: relative above the floor e_max * 2**-20, absolute below it."""
    assert dec.shape == ev.shape and dec.dtype == np.float32
    if ev.size == 0:
        return
    e_max = float(ev.max())
    floor = e_max * 2.0**-20
    err = np.abs(dec.astype(np.float64) - ev)
    big = ev >= floor
    tol = compact_error_bound(bits) * (1 + 1e-6) + 1e-7  # float32 output rounding
    assert np.all(err[big] <= tol * ev[big])
    assert np.all(err[~big] < floor)
    assert np.all(dec[ev == 0] == 0)
    assert float(dec.max()) <= e_max


def test_error_bound_values() -> None:
    assert 0.027 < COMPACT_REL_ERROR < 0.028
    assert 1.0e-4 < compact_error_bound(16) < 1.1e-4


def test_quantiser_monotone_and_extremes() -> None:
    e = np.sort(np.concatenate([[0.0], 10.0 ** np.linspace(-12, 6, 5001)])).astype(np.float32)
    k = e.size // 2
    cells = np.arange(k, dtype=np.uint32)
    ev = e[: 2 * k].reshape(k, 2)
    req = np.ones(k, bool)
    d = compact_roundtrip(req, cells, ev).ravel()
    assert np.all(np.diff(d) >= 0)  # order of evidences (within and across classes) kept
    check_bound(ev, d.reshape(-1, 2), 8)
    # the largest float32 stays finite
    big = np.array([[np.finfo(np.float32).max, 1.0]], np.float32)
    out = compact_roundtrip(np.ones(1, bool), np.zeros(1, np.uint32), big)
    assert np.all(np.isfinite(out)) and out[0, 0] == big[0, 0]


def test_compact_all_zero_evidence() -> None:
    req = np.ones(10, bool)
    cells = np.array([2, 5], np.uint32)
    out = compact_roundtrip(req, cells, np.zeros((2, 2), np.float32))
    assert np.all(out == 0)


def test_compact_plausible_is_4x_smaller() -> None:
    rng = np.random.default_rng(7)
    for _ in range(3):
        req, cells, ev = plausible_layer(rng)
        assert cells.size > 2000
        size = len(encode_compact(req, cells, ev))
        assert paper_bytes(cells.size) >= 4 * size, (cells.size, size)
        sizes = [len(encode_compact(req, cells, ev, delta=d)) for d in (True, False, None)]
        assert sizes[2] == min(sizes[:2])


def test_encoders_reject_bad_input() -> None:
    req = np.ones(10, bool)
    good = np.array([1, 3], np.uint32)
    ev = np.ones((2, 2), np.float32)
    for bad_ev in (np.array([[1, np.nan], [1, 1]], np.float32), -ev, ev[:1]):
        with pytest.raises(ValueError):
            encode_float32(good, bad_ev)
        with pytest.raises(ValueError):
            encode_compact(req, good, bad_ev)
    with pytest.raises(ValueError, match="strictly"):
        encode_float32(np.array([3, 1], np.uint32), ev)
    req[3] = False
    with pytest.raises(ValueError, match="subset"):
        encode_compact(req, good, ev)
    with pytest.raises(ValueError, match="outside"):
        encode_compact(req, np.array([1, 10], np.uint32), ev)


# --- adversarial decoding -------------------------------------------------------------------


def f32_bytes(cells: list[int], ev: list[list[float]], k: int | None = None) -> bytes:
    head = struct.pack("<2sBBI", b"GV", 1, 0, len(cells) if k is None else k)
    return head + np.array(cells, "<u4").tobytes() + np.array(ev, "<f4").tobytes()


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"", "shorter than"),
        (b"GV\x01", "shorter than"),
        (f32_bytes([1, 2], [[1, 1], [1, 1]])[:-1], "expected"),
        (f32_bytes([1, 2], [[1, 1], [1, 1]]) + b"\0", "expected"),
        (f32_bytes([1], [[1, 1]], k=2**32 - 1), "expected"),
        (b"XX" + f32_bytes([1], [[1, 1]])[2:], "magic"),
        (b"GV\x02" + f32_bytes([1], [[1, 1]])[3:], "version"),
        (b"GV\x01\x01" + f32_bytes([1], [[1, 1]])[4:], "format"),
        (f32_bytes([100], [[1, 1]]), "outside the grid"),
        (f32_bytes([5, 5], [[1, 1], [1, 1]]), "strictly"),
        (f32_bytes([6, 5], [[1, 1], [1, 1]]), "strictly"),
        (f32_bytes([1], [[math.nan, 1]]), "NaN"),
        (f32_bytes([1], [[math.inf, 1]]), "infinite"),
        (f32_bytes([1], [[-1.0, 1]]), "negative"),
    ],
)
def test_decode_float32_rejects(data: bytes, message: str) -> None:
    with pytest.raises(CpmDecodeError, match=message):
        decode_float32(data, num_grid_cells=100)


def compact_bytes(
    r: int, k: int, payload: bytes, *, flags: int = 0, e_max: float = 1.0, raw: bool = True
) -> bytes:
    """A COMPACT message with a hand-made payload (compressor 'none' unless flags say)."""
    return struct.pack("<2sBBBIIf", b"GV", 1, 1, flags, r, k, e_max) + payload


def test_decode_compact_rejects_hand_made() -> None:
    req = np.zeros(20, bool)
    req[[2, 3, 7, 11]] = True  # R = 4: bitmap 1 byte, K codes per class
    ok = compact_bytes(4, 2, bytes([0b0101, 200, 255, 10, 20]))
    c, e = decode_compact(ok, req)
    assert c.tolist() == [2, 7] and e[1, 0] == np.float32(1.0)
    cases = [
        (compact_bytes(5, 2, bytes([0b0101, 1, 1, 1, 1])), "request has 4"),
        (compact_bytes(4, 5, bytes([0xF, 1, 1, 1, 1])), "exceed"),
        (compact_bytes(4, 2, bytes([0b0111, 1, 1, 1, 1])), "marks 3 cells"),
        (compact_bytes(4, 2, bytes([0b10101, 1, 1, 1, 1])), "padding"),
        (compact_bytes(4, 2, bytes([0b0101, 1, 1, 1])), "expected 5"),
        (compact_bytes(4, 2, bytes([0b0101, 1, 1, 1, 1, 0])), "expected 5"),
        (compact_bytes(4, 2, bytes([0b0101, 1, 1, 1, 1]), e_max=math.nan), "e_max"),
        (compact_bytes(4, 2, bytes([0b0101, 1, 1, 1, 1]), e_max=math.inf), "e_max"),
        (compact_bytes(4, 2, bytes([0b0101, 1, 1, 1, 1]), e_max=-1.0), "e_max"),
        (compact_bytes(4, 2, bytes([0b0101, 1, 1, 1, 1]), e_max=0.0), "e_max = 0"),
        (compact_bytes(4, 2, bytes([0b0101, 1, 1, 1, 1]), flags=3), "flags"),
        (compact_bytes(4, 2, bytes([0b0101, 1, 1, 1, 1]), flags=0x40), "flags"),
        (compact_bytes(4, 2, b"\x78\x9c garbage", flags=1), "decompress|truncated"),
        (compact_bytes(4, 2, zlib.compress(bytes([5, 1, 1, 1, 1])) + b"x", flags=1), "trailing"),
        (compact_bytes(4, 2, zlib.compress(bytes([5, 1, 1, 1])), flags=1), "expected 5"),
        (compact_bytes(4, 2, b"\x00\x01\x02", flags=2), "holds 0 bytes"),
        (compact_bytes(4, 2, b"\x01\x00", flags=2), "decompress|truncated"),
        (b"GV\x01\x00" + ok[4:], "format"),
        (b"gv" + ok[2:], "magic"),
        (b"GV\x07" + ok[3:], "version"),
        (ok[:10], "shorter than"),
    ]
    for data, message in cases:
        with pytest.raises(CpmDecodeError, match=message):
            decode_compact(data, req)


def test_decode_compact_every_truncation() -> None:
    rng = np.random.default_rng(3)
    req, cells, ev = plausible_layer(rng, 60, 60)
    for compressor in ("zlib", "lzma", "none"):
        data = encode_compact(req, cells, ev, compressor=compressor)
        for cut in range(len(data)):
            with pytest.raises(CpmDecodeError):
                decode_compact(data[:cut], req)


def test_decode_compact_random_bytes_never_crash() -> None:
    rng = np.random.default_rng(4)
    req = rng.random(500) < 0.3
    r = int(req.sum())
    for i in range(2000):
        flags = int(rng.choice([0, 1, 2, 4, 5, 8, 9, 13]))
        k = int(rng.integers(0, r + 2))
        body = rng.integers(0, 256, int(rng.integers(0, 400)), dtype=np.uint8).tobytes()
        if i % 2 and flags & 3 == 1:
            body = zlib.compress(body)
        data = compact_bytes(r, k, body, flags=flags, e_max=float(rng.uniform(0, 10)))
        try:
            c, e = decode_compact(data, req)
        except CpmDecodeError:
            continue
        assert c.size == k and np.all(req[c]) and np.all(np.isfinite(e)) and np.all(e >= 0)


def test_decode_compact_mutated_valid_payloads_both_outcomes() -> None:
    """Random bytes never decode (above); mutations of VALID payloads do, often enough that
    the check of the decoded output runs: bit flips, byte overwrites, truncation and
    extension of real encodings, every compressor, both code widths."""
    rng = np.random.default_rng(5)
    outcomes = {"decoded": 0, "refused": 0}
    for i in range(3000):
        req, cells, ev = plausible_layer(rng, 40, 40)
        compressor = ("zlib", "lzma", "none")[i % 3]
        data = bytearray(
            encode_compact(req, cells, ev, bits=(8, 16)[i % 2], compressor=compressor)
        )
        kind = rng.integers(4)
        if kind == 0:  # flip 1-3 bits anywhere
            for pos in rng.integers(0, 8 * len(data), rng.integers(1, 4)):
                data[pos // 8] ^= 1 << (pos % 8)
        elif kind == 1:  # overwrite a byte (header fields included)
            data[rng.integers(len(data))] = rng.integers(256)
        elif kind == 2:
            del data[rng.integers(len(data)) :]
        else:
            data += rng.integers(0, 256, rng.integers(1, 9), dtype=np.uint8).tobytes()
        try:
            c, e = decode_compact(bytes(data), req)
        except CpmDecodeError:
            outcomes["refused"] += 1
            continue
        outcomes["decoded"] += 1
        assert c.dtype == np.uint32 and np.all(np.diff(c.astype(np.int64)) > 0)
        assert np.all(req[c]) and e.shape == (c.size, 2)
        assert np.all(np.isfinite(e)) and np.all(e >= 0)
    # both outcomes, each in a good share of the cases
    # measured with this seed: 420 decoded, 2,580 refused
    assert min(outcomes.values()) >= 300, outcomes


def test_decompression_bomb_is_cut_off() -> None:
    req = np.ones(N, bool)  # the largest honest payload: N / 8 + 2 N bytes
    bomb = zlib.compress(b"\0" * 50_000_000, 9)
    assert len(bomb) < 100_000
    tracemalloc.start()
    for data in (compact_bytes(N, N, bomb, flags=1), compact_bytes(N, 10, bomb, flags=1)):
        with pytest.raises(CpmDecodeError, match="too long"):
            decode_compact(data, req)
    with pytest.raises(CpmDecodeError, match="too long"):
        decode_request_mask(bomb, N, MaskEncoding.ZLIB)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 4_000_000  # far below the 50 MB the bomb expands to


# --- request masks --------------------------------------------------------------------------


def test_request_mask_roundtrip() -> None:
    rng = np.random.default_rng(5)
    for i in range(300):
        n = int(rng.integers(1, 5000))
        req, _, _ = random_case(rng, n)
        for enc in (MaskEncoding.PACKED, MaskEncoding.ZLIB, None):
            used, data = encode_request_mask(req, enc)
            if enc is not None:
                assert used == enc
            if used == MaskEncoding.PACKED:
                assert data == np.packbits(req, bitorder="little").tobytes()
            else:
                assert zlib.decompress(data) == np.packbits(req, bitorder="little").tobytes()
            np.testing.assert_array_equal(decode_request_mask(data, n, used), req, str(i))
    blob = np.zeros(N, bool)
    blob[1000:9000] = True
    used, data = encode_request_mask(blob)
    assert used == MaskEncoding.ZLIB and len(data) < 200


def test_decode_request_mask_rejects() -> None:
    good = np.packbits(np.ones(10, bool), bitorder="little").tobytes()
    assert decode_request_mask(good, 10, 0).all()
    cases = [
        (good[:1], 10, 0, "expected 2"),
        (good + b"\0", 10, 0, "expected 2"),
        (good, 9, 0, "padding"),
        (good, 10, 2, "neither"),
        (b"not zlib", 10, 1, "decompress"),
        (zlib.compress(good[:1]), 10, 1, "expected 2"),
        (zlib.compress(good) + b"\0", 10, 1, "trailing"),
    ]
    for data, n, enc, message in cases:
        with pytest.raises(CpmDecodeError, match=message):
            decode_request_mask(data, n, enc)


def test_validate_float32_arrays() -> None:
    cells = np.array([1, 4], np.uint32)
    flat = np.array([1, 2, 3, 4], np.float32)
    c, e = validate_float32(cells, flat, num_grid_cells=5)
    assert c.tolist() == [1, 4] and e.tolist() == [[1, 2], [3, 4]]
    cases = [
        (cells, flat[:3], 5, "need 2 K"),
        (cells, flat, 4, "outside the grid"),
        (cells[::-1].copy(), flat, 5, "strictly"),
        (cells.astype(np.float32), flat, 5, "dtype"),
        (np.array([-1, 2]), flat, 5, "uint32"),
        (cells, np.array([1, np.inf, 3, 4], np.float32), 5, "infinite"),
        (cells, -flat, 5, "negative"),
    ]
    for c_in, e_in, n, message in cases:
        with pytest.raises(CpmDecodeError, match=message):
            validate_float32(c_in, e_in, num_grid_cells=n)


@pytest.mark.parametrize("bits", [8, 16])
def test_dequantise_by_table_equals_the_formula_bit_for_bit(bits: int) -> None:
    """Large frames decode through a table of every code value: same float32 values."""
    from gevbev_core.cpm.encoding import _LEVELS, _dequantise, _step

    levels = _LEVELS[bits]
    rng = np.random.default_rng(bits)
    codes = rng.integers(0, levels + 1, (levels + 7, 2)).astype(np.uint16)
    codes[:3] = [[0, levels], [1, 0], [levels, levels]]
    e_max = 37.25
    direct = e_max * np.exp((codes.astype(np.float64) - levels) * _step(bits))
    ref = np.where(codes > 0, direct, 0.0).astype(np.float32)
    np.testing.assert_array_equal(_dequantise(codes, e_max, bits), ref)
    np.testing.assert_array_equal(_dequantise(codes[:5], e_max, bits), ref[:5])  # small: direct

"""COMPACT keypoints: round trip within the stated bounds, strict decoding of bad input."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from gevbev_core.cpm.keypoint_encoding import (
    KEYPOINT_XYZ_STEP,
    MAX_KEYPOINTS,
    decode_keypoints,
    encode_keypoints,
    keypoint_feature_error,
)
from gevbev_core.errors import CpmDecodeError
from gevbev_core.model.heads.keypoints import Keypoints, stage_two_bytes


def _keypoints(q: int = 3000, c: int = 32, seed: int = 0) -> Keypoints:
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-50, 50, (q, 3)).astype(np.float32)
    feats = np.maximum(rng.normal(0.3, 1.0, (q, c)), 0).astype(np.float32)  # post-ReLU
    feats[:, 5] = 0.0  # a dead channel
    return Keypoints(xyz, feats, "cav_650/lidar")


@pytest.mark.parametrize("q", [0, 1, 3000])
def test_round_trip_within_the_bounds(q: int) -> None:
    kp = _keypoints(q)
    back = decode_keypoints(encode_keypoints(kp), kp.frame_id)
    assert len(back) == q and back.channels == 32 and back.frame_id == kp.frame_id
    if q:
        assert np.abs(back.xyz - kp.xyz).max() <= KEYPOINT_XYZ_STEP / 2 + 1e-5
        err = np.abs(back.features - kp.features).max()
        assert err <= keypoint_feature_error(kp) * (1 + 1e-5) + 1e-7
        np.testing.assert_array_equal(back.features[:, 5], 0.0)


def test_compact_is_much_smaller_than_float32() -> None:
    kp = _keypoints(4096)
    packed = len(encode_keypoints(kp))
    float32 = stage_two_bytes(0, float32_keypoints=(4096, 32))
    assert float32 / stage_two_bytes(0, packed_keypoints=packed) > 3.5


def test_encode_rejects_what_it_cannot_hold() -> None:
    far = _keypoints(5)
    far.xyz[0, 0] = 400.0  # beyond 32767 cm
    with pytest.raises(ValueError, match="beyond"):
        encode_keypoints(far)
    nan = _keypoints(5)
    nan.features[1, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        encode_keypoints(nan)


def _head(q: int, c: int, step: float = 0.01, magic: bytes = b"GK", version: int = 1) -> bytes:
    return struct.pack("<2sBBIHf", magic, version, 0, q, c, step)


def test_bad_input_fails_with_a_clear_error() -> None:
    good = encode_keypoints(_keypoints(100))
    cases = {
        "shorter than": good[:5],
        "not a keypoint payload": b"XX" + good[2:],
        "truncated in the feature ranges": good[:20],
        "or truncated": good[:-7],
        "trailing": good + b"\0",
        "claims": _head(MAX_KEYPOINTS + 1, 32) + bytes(256),
        "bad coordinate step": _head(1, 1, step=float("nan")) + bytes(8),
        "allowed": _head(1, 1, step=3e38)
        + struct.pack("<2f", 0.0, 1.0)
        + zlib.compress(struct.pack("<3h", 32767, 0, 0) + bytes(1)),
        "not finite or not ordered": _head(0, 1) + struct.pack("<2f", 1.0, 0.0),
    }
    for what, data in cases.items():
        with pytest.raises(CpmDecodeError, match=what):
            decode_keypoints(data, "x")


def test_a_decompression_bomb_is_cut_off() -> None:
    # Claims 10 keypoints of 1 channel (70 bytes) but inflates to 50 MB: rejected without
    # inflating it.
    bomb = _head(10, 1) + struct.pack("<2f", 0.0, 1.0) + zlib.compress(bytes(50_000_000), 9)
    with pytest.raises(CpmDecodeError, match=r"too long|holds"):
        decode_keypoints(bomb, "x")


def test_reader_limits_are_checked_before_anything_is_inflated() -> None:
    # 65536 keypoints x 1024 channels of zeros compress to ~70 KB but would inflate to
    # 67 MB and several float arrays of that size: a reader that needs 32 channels, or at
    # most 4096 keypoints, rejects the header first.
    huge = _head(MAX_KEYPOINTS, 1024) + bytes(8 * 1024)
    with pytest.raises(CpmDecodeError, match="the reader expects 32"):
        decode_keypoints(huge + b"x", "x", channels=32)
    with pytest.raises(CpmDecodeError, match="at most 4096"):
        decode_keypoints(huge + b"x", "x", max_keypoints=4096)
    kp = _keypoints(10, 8)
    assert len(decode_keypoints(encode_keypoints(kp), "x", channels=8, max_keypoints=10)) == 10

"""COMPACT stage-two keypoints: int16 centimetre coordinates, 8-bit features, zlib."""

from __future__ import annotations

import struct
import zlib

import numpy as np

from gevbev_core.cpm.encoding import ZLIB_LEVEL, decompress_exact
from gevbev_core.errors import CpmDecodeError
from gevbev_core.model.keypoints import Keypoints

__all__ = [
    "KEYPOINT_XYZ_STEP",
    "MAX_KEYPOINTS",
    "MAX_KEYPOINT_CHANNELS",
    "decode_keypoints",
    "encode_keypoints",
    "keypoint_feature_error",
]

_MAGIC, _VERSION = b"GK", 1
_HEAD = struct.Struct("<2sBBIHf")  # magic, version, flags (0), Q, C, xyz step (m)
#: Coordinate step (m): errors <= 5 mm, range +-327 m around the sensor.
KEYPOINT_XYZ_STEP = 0.01
#: A message claiming more keypoints or channels than this is rejected before any allocation.
MAX_KEYPOINTS = 1 << 16
MAX_KEYPOINT_CHANNELS = 1024
_LEVELS = 255


def _fail(what: str) -> CpmDecodeError:
    return CpmDecodeError(f"COMPACT keypoints: {what}")


def encode_keypoints(kp: Keypoints, *, step: float = KEYPOINT_XYZ_STEP) -> bytes:
    """Header, per-channel feature ranges (float32 min, max), then zlib of int16 xyz / step
    [Q, 3] and uint8 features [Q, C] quantised over each channel's range. ValueError when a
    keypoint lies beyond 32767 steps or a value is not finite."""
    q, c = len(kp), kp.channels
    if q > MAX_KEYPOINTS or c > MAX_KEYPOINT_CHANNELS:
        raise ValueError(f"encode_keypoints: {q} keypoints x {c} channels exceed the format")
    if not (np.isfinite(kp.xyz).all() and np.isfinite(kp.features).all()):
        raise ValueError("encode_keypoints: non-finite keypoint coordinates or features")
    xyz = np.round(kp.xyz.astype(np.float64) / step)
    if q and np.abs(xyz).max() > 32767:
        raise ValueError(f"encode_keypoints: a keypoint lies beyond {32767 * step:.0f} m")
    lo = kp.features.min(axis=0) if q else np.zeros(c, np.float32)
    hi = kp.features.max(axis=0) if q else np.zeros(c, np.float32)
    span = np.where(hi > lo, hi - lo, 1.0).astype(np.float64)
    codes = np.round((kp.features - lo) / span * _LEVELS).astype(np.uint8)
    raw = xyz.astype("<i2").tobytes() + codes.tobytes()
    ranges = np.stack([lo, hi], axis=1).astype("<f4").tobytes()
    return _HEAD.pack(_MAGIC, _VERSION, 0, q, c, step) + ranges + zlib.compress(raw, ZLIB_LEVEL)


def keypoint_feature_error(kp: Keypoints) -> float:
    """Largest absolute feature error encode_keypoints makes on kp: half a quantisation step
    of the widest channel (coordinates: KEYPOINT_XYZ_STEP / 2)."""
    if len(kp) == 0:
        return 0.0
    return float((kp.features.max(axis=0) - kp.features.min(axis=0)).max()) / (2 * _LEVELS)


def decode_keypoints(data: bytes, frame_id: str) -> Keypoints:
    """Keypoints of encode_keypoints bytes; CpmDecodeError on any inconsistency (magic,
    version, sizes, truncation, a bomb, non-finite ranges), never a crash."""
    data = bytes(data)
    if len(data) < _HEAD.size:
        raise _fail(f"{len(data)} bytes, shorter than the {_HEAD.size}-byte header")
    magic, version, flags, q, c, step = _HEAD.unpack_from(data)
    if magic != _MAGIC or version != _VERSION or flags != 0:
        raise _fail(f"not a keypoint payload (magic {magic!r}, version {version}, flags {flags})")
    if q > MAX_KEYPOINTS or c > MAX_KEYPOINT_CHANNELS:
        raise _fail(f"claims {q} keypoints x {c} channels (at most {MAX_KEYPOINTS} x 1024)")
    if not (np.isfinite(step) and step > 0):
        raise _fail(f"bad coordinate step {step}")
    n_ranges = 8 * c
    if len(data) < _HEAD.size + n_ranges:
        raise _fail("truncated in the feature ranges")
    ranges = np.frombuffer(data, "<f4", 2 * c, _HEAD.size).reshape(c, 2).astype(np.float64)
    if not np.isfinite(ranges).all() or (ranges[:, 1] < ranges[:, 0]).any():
        raise _fail("feature ranges are not finite or not ordered")
    raw = decompress_exact(data[_HEAD.size + n_ranges :], 1, q * (6 + c), "COMPACT keypoints")
    xyz = np.frombuffer(raw, "<i2", 3 * q).reshape(q, 3).astype(np.float64) * step
    codes = np.frombuffer(raw, np.uint8, q * c, 6 * q).reshape(q, c).astype(np.float64)
    lo, hi = ranges[:, 0], ranges[:, 1]
    span = np.where(hi > lo, hi - lo, 1.0)
    feats = lo + codes / _LEVELS * span
    return Keypoints(xyz.astype(np.float32), feats.astype(np.float32), frame_id)

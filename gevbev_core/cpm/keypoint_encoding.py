"""COMPACT stage-two keypoints: int16 centimetre coordinates, 8-bit features, zlib."""

from __future__ import annotations

import struct
import zlib

import numpy as np

from gevbev_core.cpm.encoding import ZLIB_LEVEL, decompress_exact
from gevbev_core.errors import CpmDecodeError
from gevbev_core.model.heads.keypoints import Keypoints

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
#: Coordinate steps (m) a payload may use: 0.1 mm .. 1 m (32767 steps stay finite in float32).
_MIN_STEP, _MAX_STEP = 1e-4, 1.0


def _fail(what: str) -> CpmDecodeError:
    return CpmDecodeError(f"COMPACT keypoints: {what}")


def encode_keypoints(kp: Keypoints, *, step: float = KEYPOINT_XYZ_STEP) -> bytes:
    """Header, per-channel feature ranges (float32 min, max), then zlib of int16 xyz / step
    [Q, 3] and uint8 features [Q, C] quantised over each channel's range. ValueError when a
    keypoint lies beyond 32767 steps or a value is not finite."""
    q, c = len(kp), kp.channels
    if q > MAX_KEYPOINTS or c > MAX_KEYPOINT_CHANNELS:
        raise ValueError(f"encode_keypoints: {q} keypoints x {c} channels exceed the format")
    if not _MIN_STEP <= step <= _MAX_STEP:
        raise ValueError(f"encode_keypoints: step {step} m outside {_MIN_STEP} .. {_MAX_STEP}")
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


def decode_keypoints(
    data: bytes,
    frame_id: str,
    *,
    channels: int | None = None,
    max_keypoints: int = MAX_KEYPOINTS,
) -> Keypoints:
    """Keypoints of encode_keypoints bytes; CpmDecodeError on any inconsistency (magic,
    version, sizes, truncation, a bomb, non-finite ranges or coordinates), never a crash.

    channels: the feature width the reader expects; max_keypoints: the most it accepts. Both
    are checked on the header, before anything is inflated or allocated.
    """
    data = bytes(data)
    if len(data) < _HEAD.size:
        raise _fail(f"{len(data)} bytes, shorter than the {_HEAD.size}-byte header")
    magic, version, flags, q, c, step = _HEAD.unpack_from(data)
    if magic != _MAGIC or version != _VERSION or flags != 0:
        raise _fail(f"not a keypoint payload (magic {magic!r}, version {version}, flags {flags})")
    limit = min(max_keypoints, MAX_KEYPOINTS)
    if q > limit or c > MAX_KEYPOINT_CHANNELS:
        raise _fail(f"claims {q} keypoints x {c} channels (at most {limit} x 1024)")
    if channels is not None and c != channels:
        raise _fail(f"{c} feature channels, the reader expects {channels}")
    if not (_MIN_STEP <= step <= _MAX_STEP):
        raise _fail(f"bad coordinate step {step} (allowed {_MIN_STEP} .. {_MAX_STEP} m)")
    n_ranges = 8 * c
    if len(data) < _HEAD.size + n_ranges:
        raise _fail("truncated in the feature ranges")
    ranges = np.frombuffer(data, "<f4", 2 * c, _HEAD.size).reshape(c, 2).astype(np.float64)
    if not np.isfinite(ranges).all() or (ranges[:, 1] < ranges[:, 0]).any():
        raise _fail("feature ranges are not finite or not ordered")
    raw = decompress_exact(data[_HEAD.size + n_ranges :], 1, q * (6 + c), "COMPACT keypoints")
    xyz = (np.frombuffer(raw, "<i2", 3 * q).reshape(q, 3) * np.float64(step)).astype(np.float32)
    codes = np.frombuffer(raw, np.uint8, q * c, 6 * q).reshape(q, c)
    lo, hi = ranges[:, 0], ranges[:, 1]
    scale = (np.where(hi > lo, hi - lo, 1.0) / _LEVELS).astype(np.float32)
    # float32 throughout: the output is the only Q x C array made
    feats = codes.astype(np.float32)
    feats *= scale
    feats += lo.astype(np.float32)
    if not (np.isfinite(xyz).all() and np.isfinite(feats).all()):
        raise _fail("decoded coordinates or features are not finite")
    return Keypoints(xyz, feats, frame_id)

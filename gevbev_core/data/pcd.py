"""PCD (ASCII / binary, Open3D style) and float32 `.bin` point files, read and write."""

# Intensity in OPV2V's PCD files: OPV2V wrote LiDAR intensity i in [0, 1] as Open3D colours
# (i, 0, 0); Open3D packs colours into the float field `rgb` as the bits of the uint32
# (r << 16) | (g << 8) | b with r = round(255 * clip(c, 0, 1)). So decoding takes the float32
# bits, r = (u >> 16) & 0xFF, i = r / 255 (8-bit: intensities come back within 1/(2*255)), and
# encoding writes g = b = 0 like the dataset. Files with a float `intensity` field (V2V4Real and
# most other datasets) are read as is, divided by 255 when any value exceeds 1 (raw 8-bit
# sensors). Files with neither field get intensity 0. Points with a non-finite coordinate
# (organised clouds mark missing returns with NaN) are dropped, as Open3D does.
#
# `.bin`: N x 4 little-endian float32, columns x, y, z, intensity in [0, 1] (KITTI layout; what
# write_bin writes). The GevBEV authors' augmented OPV2V set stores a CARLA semantic label in the
# fourth column instead: read that with read_bin(), which returns the raw [N, 4] array.

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gevbev_core.data.types import F32, PointCloud
from gevbev_core.errors import DataFormatError

__all__ = [
    "PcdHeader",
    "decode_rgb_intensity",
    "encode_rgb_intensity",
    "read_bin",
    "read_bin_points",
    "read_pcd",
    "read_pcd_fields",
    "read_pcd_header",
    "write_bin",
    "write_pcd",
]

_REQUIRED = ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT", "POINTS", "DATA")
_NP_TYPES = {
    ("F", 4): "<f4",
    ("F", 8): "<f8",
    ("U", 1): "<u1",
    ("U", 2): "<u2",
    ("U", 4): "<u4",
    ("U", 8): "<u8",
    ("I", 1): "<i1",
    ("I", 2): "<i2",
    ("I", 4): "<i4",
    ("I", 8): "<i8",
}


@dataclass(frozen=True)
class PcdHeader:
    """The header of one PCD file; data_offset is the byte where the point data begins."""

    fields: tuple[str, ...]
    sizes: tuple[int, ...]
    types: tuple[str, ...]
    counts: tuple[int, ...]
    width: int
    height: int
    points: int
    data: str  # "ascii" | "binary" | "binary_compressed"
    data_offset: int

    def dtype(self) -> np.dtype[np.void]:
        """Structured little-endian dtype of one binary record."""
        return np.dtype(
            [
                (f, _NP_TYPES[(t, s)], (c,)) if c > 1 else (f, _NP_TYPES[(t, s)])
                for f, s, t, c in zip(
                    self.fields, self.sizes, self.types, self.counts, strict=True
                )
            ]
        )


def _fail(path: Path, what: str) -> DataFormatError:
    return DataFormatError(f"{path}: {what}")


def _parse_header(path: Path, raw: bytes) -> PcdHeader:
    entries: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in entries:
        end = raw.find(b"\n", pos)
        if end < 0:
            if pos >= len(raw):
                missing = [k for k in _REQUIRED if k not in entries]
                raise _fail(path, f"PCD header has no {' / '.join(missing)} line(s)")
            end = len(raw)
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        entries[key.upper()] = vals
    missing = [k for k in _REQUIRED if k not in entries]
    if missing:
        raise _fail(path, f"PCD header has no {' / '.join(missing)} line(s) before DATA")
    fields = tuple(entries["FIELDS"])
    n_f = len(fields)
    try:
        sizes = tuple(int(v) for v in entries["SIZE"])
        counts = tuple(int(v) for v in entries.get("COUNT", ["1"] * n_f))
        width, height, points = (int(entries[k][0]) for k in ("WIDTH", "HEIGHT", "POINTS"))
    except (ValueError, IndexError) as e:
        raise _fail(path, f"PCD header SIZE/COUNT/WIDTH/HEIGHT/POINTS not integers ({e})") from e
    types = tuple(v.upper() for v in entries["TYPE"])
    if not (len(sizes) == len(types) == len(counts) == n_f) or n_f == 0:
        raise _fail(
            path,
            f"PCD header FIELDS ({n_f}), SIZE ({len(sizes)}), TYPE ({len(types)}) and COUNT "
            f"({len(counts)}) must have one entry per field",
        )
    for f, t, s in zip(fields, types, sizes, strict=True):
        if (t, s) not in _NP_TYPES:
            raise _fail(path, f"PCD field {f!r} has unsupported TYPE {t} SIZE {s}")
    if points != width * height:
        raise _fail(path, f"PCD header POINTS {points} != WIDTH {width} * HEIGHT {height}")
    data = entries["DATA"][0].lower() if entries["DATA"] else ""
    if data not in ("ascii", "binary", "binary_compressed"):
        raise _fail(path, f"PCD DATA must be ascii or binary, got {data!r}")
    return PcdHeader(fields, sizes, types, counts, width, height, points, data, pos)


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as e:
        raise DataFormatError(f"{path}: cannot read point file ({e.strerror})") from e


def read_pcd_header(path: str | Path) -> PcdHeader:
    """Parse only the header of a PCD file."""
    p = Path(path)
    return _parse_header(p, _read_bytes(p))


def read_pcd_fields(path: str | Path) -> dict[str, NDArray[np.generic]]:
    """Every field of a PCD file as an array [N] (or [N, COUNT]) in the file's own type.

    For ASCII files float fields come back as float32 (as Open3D writes them), integer
    fields as their declared type. binary_compressed (LZF) is not supported.
    """
    p = Path(path)
    raw = _read_bytes(p)
    h = _parse_header(p, raw)
    dt = h.dtype()
    if h.data == "binary_compressed":
        raise _fail(p, "PCD DATA binary_compressed is not supported; re-save as ascii or binary")
    if h.data == "binary":
        need = h.points * dt.itemsize
        if len(raw) - h.data_offset < need:
            raise _fail(
                p,
                f"truncated binary PCD data: {h.points} points need {need} bytes, "
                f"found {len(raw) - h.data_offset}",
            )
        rec = np.frombuffer(raw, dtype=dt, count=h.points, offset=h.data_offset)
        return {f: np.array(rec[f]) for f in h.fields}
    return _parse_ascii(p, raw[h.data_offset :], h)


def _parse_ascii(path: Path, body: bytes, h: PcdHeader) -> dict[str, NDArray[np.generic]]:
    n_cols = sum(h.counts)
    if h.points == 0:
        table = np.zeros((0, n_cols))
    else:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
                # np.loadtxt is C-implemented since numpy 1.23: the fastest text parser here.
                table = np.loadtxt(io.BytesIO(body), dtype=np.float64, ndmin=2, comments=None)
        except ValueError as e:
            raise _fail(path, f"malformed ASCII PCD data (non-numeric or ragged rows): {e}") from e
        if table.shape[0] == 0:
            table = np.zeros((0, n_cols))
        if table.shape[1] != n_cols:
            raise _fail(path, f"ASCII PCD rows have {table.shape[1]} values, header says {n_cols}")
        if table.shape[0] != h.points:
            raise _fail(
                path,
                f"ASCII PCD has {table.shape[0]} rows but POINTS {h.points} "
                "(truncated or padded file)",
            )
    out: dict[str, NDArray[np.generic]] = {}
    col = 0
    for f, t, s, c in zip(h.fields, h.types, h.sizes, h.counts, strict=True):
        block = table[:, col : col + c]
        col += c
        arr = block.astype(np.float32 if (t == "F" and s == 4) else _NP_TYPES[(t, s)])
        out[f] = arr[:, 0] if c == 1 else arr
    return out


def decode_rgb_intensity(rgb: NDArray[np.generic]) -> F32:
    """Float32[N] intensity = red channel / 255 of packed `rgb` values (float32 bits or uint32)."""
    a = np.asarray(rgb)
    u = a.astype(np.uint32) if a.dtype.kind in "ui" else a.astype(np.float32).view(np.uint32)
    return (((u >> 16) & 0xFF).astype(np.float32) / np.float32(255.0)).astype(np.float32)


def encode_rgb_intensity(intensity: NDArray[np.floating]) -> F32:
    """Float32[N] packed `rgb` with r = round(255 * clip(i, 0, 1)), g = b = 0 (Open3D / OPV2V)."""
    r = np.rint(np.clip(np.asarray(intensity, np.float64), 0.0, 1.0) * 255.0).astype(np.uint32)
    return np.asarray((r << 16).view(np.float32), np.float32)


def read_pcd(path: str | Path, *, frame_id: str = "lidar") -> PointCloud:
    """PointCloud of a PCD file with fields x, y, z and rgb or intensity (see module notes).

    No frame conversion happens here: the points are in whatever frame the file uses.
    """
    p = Path(path)
    f = read_pcd_fields(p)
    for k in ("x", "y", "z"):
        if k not in f or f[k].ndim != 1:
            raise _fail(p, f"PCD has no scalar field {k!r} (fields: {' '.join(f)})")
    xyz = np.stack([f["x"], f["y"], f["z"]], axis=1).astype(np.float32)
    n = xyz.shape[0]
    if "rgb" in f or "rgba" in f:
        inten = decode_rgb_intensity(f["rgb"] if "rgb" in f else f["rgba"])
    elif "intensity" in f:
        inten = np.asarray(f["intensity"], np.float32).reshape(n)
        if n and float(np.nanmax(inten)) > 1.0:
            inten = inten / np.float32(255.0)
    else:
        inten = np.zeros(n, np.float32)
    keep = np.isfinite(xyz).all(axis=1)
    if not keep.all():
        xyz, inten = xyz[keep], inten[keep]
    return PointCloud(np.ascontiguousarray(xyz), np.ascontiguousarray(inten), frame_id)


def write_pcd(path: str | Path, cloud: PointCloud, *, binary: bool = False) -> None:
    """Write x y z rgb (intensity packed as the red channel) like Open3D, ASCII unless binary.

    ASCII values carry 9 significant digits, so float32 coordinates read back bit-exact.
    """
    p = Path(path)
    n = len(cloud)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z rgb\n"
        f"SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {'binary' if binary else 'ascii'}\n"
    )
    table = np.empty((n, 4), np.float32)
    table[:, :3] = cloud.xyz
    table[:, 3] = encode_rgb_intensity(cloud.intensity)
    if binary:
        body = table.astype("<f4").tobytes()
    else:
        # One %-format over all values: far faster than np.savetxt's per-row loop.
        body = (("%.9g %.9g %.9g %.9g\n" * n) % tuple(table.astype(np.float64).ravel())).encode()
    p.write_bytes(header.encode("ascii") + body)


def read_bin(path: str | Path) -> F32:
    """Float32[N, 4] raw rows of a `.bin` point file."""
    p = Path(path)
    raw = _read_bytes(p)
    if len(raw) % 16:
        raise _fail(p, f".bin size {len(raw)} bytes is not a multiple of 16 (N x 4 float32)")
    return np.frombuffer(raw, dtype="<f4").reshape(-1, 4).astype(np.float32)


def read_bin_points(path: str | Path, *, frame_id: str = "lidar") -> PointCloud:
    """PointCloud of a `.bin` file whose fourth column is intensity in [0, 1]."""
    a = read_bin(path)
    return PointCloud(np.ascontiguousarray(a[:, :3]), np.ascontiguousarray(a[:, 3]), frame_id)


def write_bin(path: str | Path, cloud: PointCloud) -> None:
    """Write N x 4 float32 (x, y, z, intensity)."""
    table = np.empty((len(cloud), 4), "<f4")
    table[:, :3] = cloud.xyz
    table[:, 3] = cloud.intensity
    Path(path).write_bytes(table.tobytes())

"""PCD / .bin IO: hand-written files, Open3D rgb packing, round trips, bad inputs."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from gevbev_core.data.pcd import (
    decode_rgb_intensity,
    encode_rgb_intensity,
    read_bin,
    read_bin_points,
    read_pcd,
    read_pcd_fields,
    read_pcd_header,
    write_bin,
    write_pcd,
)
from gevbev_core.data.types import PointCloud
from gevbev_core.errors import DataFormatError

OPEN3D_HEADER = """# .PCD v0.7 - Point Cloud Data file format
VERSION 0.7
FIELDS x y z rgb
SIZE 4 4 4 4
TYPE F F F F
COUNT 1 1 1 1
WIDTH {n}
HEIGHT 1
VIEWPOINT 0 0 0 1 0 0 0
POINTS {n}
DATA ascii
"""

# rgb floats as Open3D writes them for colours (r, 0, 0): the float32 whose bits are r << 16.
# 2.34180515e-38 = bits 0x00FF0000 (r 255), 1.17549435e-38 = 0x00800000 (r 128, FLT_MIN),
# 4.6836103e-39 = 0x00330000 (r 51).
HAND_ROWS = """1.5 -2.25 0.125 2.34180515e-38
-10.0 3.0 -1.75 1.17549435e-38
0.0 0.0 0.0 4.6836103e-39
42.5 -0.5 2.0 0
"""


def _ref_decode(values: list[float]) -> list[float]:
    """Slow reference: one struct round trip per value."""
    out = []
    for v in values:
        (u,) = struct.unpack("<I", struct.pack("<f", v))
        out.append(((u >> 16) & 0xFF) / 255.0)
    return out


def _ref_encode(values: list[float]) -> list[int]:
    return [(round(min(max(v, 0.0), 1.0) * 255) & 0xFF) << 16 for v in values]


def test_hand_written_open3d_ascii(tmp_path: Path) -> None:
    p = tmp_path / "000068.pcd"
    p.write_text(OPEN3D_HEADER.format(n=4) + HAND_ROWS)
    cloud = read_pcd(p, frame_id="velo")
    assert cloud.frame_id == "velo"
    np.testing.assert_array_equal(
        cloud.xyz, [[1.5, -2.25, 0.125], [-10, 3, -1.75], [0, 0, 0], [42.5, -0.5, 2.0]]
    )
    np.testing.assert_allclose(cloud.intensity, [1.0, 128 / 255, 51 / 255, 0.0], rtol=1e-6)
    assert cloud.xyz.dtype == np.float32 and cloud.intensity.dtype == np.float32
    h = read_pcd_header(p)
    assert (h.fields, h.points, h.data) == (("x", "y", "z", "rgb"), 4, "ascii")


def test_decode_encode_match_slow_reference() -> None:
    rng = np.random.default_rng(0)
    inten = np.r_[rng.uniform(-0.2, 1.2, 500), 0.0, 1.0, 0.5, 1 / 255]
    packed = encode_rgb_intensity(inten)
    assert packed.dtype == np.float32
    assert packed.view(np.uint32).tolist() == _ref_encode(inten.tolist())
    np.testing.assert_allclose(decode_rgb_intensity(packed), _ref_decode(packed.tolist()))
    # rgb with g and b set (a real colour) keeps only red
    u = np.array([(200 << 16) | (17 << 8) | 99], np.uint32)
    np.testing.assert_allclose(decode_rgb_intensity(u.view(np.float32)), [200 / 255])
    np.testing.assert_allclose(decode_rgb_intensity(u), [200 / 255])  # TYPE U rgb
    assert decode_rgb_intensity(np.zeros(0, np.float32)).shape == (0,)


def test_intensity_field_extra_fields_and_counts(tmp_path: Path) -> None:
    p = tmp_path / "v2v.pcd"
    p.write_text(
        "VERSION .7\nFIELDS x y z intensity ring normal\nSIZE 4 4 4 4 2 4\nTYPE F F F F U F\n"
        "COUNT 1 1 1 1 1 2\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n"
        "1 2 3 0.25 7 0.5 0.5\n4 5 6 0.75 31 1 0\n"
    )
    cloud = read_pcd(p)
    np.testing.assert_array_equal(cloud.xyz, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_allclose(cloud.intensity, [0.25, 0.75])
    f = read_pcd_fields(p)
    assert f["ring"].dtype == np.uint16 and f["ring"].tolist() == [7, 31]
    assert f["normal"].shape == (2, 2)
    # 8-bit intensities (any value > 1) are scaled to [0, 1]
    p.write_text(p.read_text().replace("0.25", "51").replace("0.75", "255"))
    np.testing.assert_allclose(read_pcd(p).intensity, [0.2, 1.0], rtol=1e-6)


def test_binary_pcd_hand_packed(tmp_path: Path) -> None:
    header = (
        "VERSION 0.7\nFIELDS x y z intensity t\nSIZE 4 4 4 4 8\nTYPE F F F F F\n"
        "COUNT 1 1 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA binary\n"
    )
    rows = [(1.0, -2.0, 3.5, 0.5, 0.1), (float("nan"), 0.0, 0.0, 0.0, 0.2), (7, 8, 9, 1, 0.3)]
    body = b"".join(struct.pack("<ffffd", *r) for r in rows)
    p = tmp_path / "b.pcd"
    p.write_bytes(header.encode() + body)
    cloud = read_pcd(p)  # the NaN point is dropped
    np.testing.assert_array_equal(cloud.xyz, [[1, -2, 3.5], [7, 8, 9]])
    np.testing.assert_array_equal(cloud.intensity, [0.5, 1.0])
    assert read_pcd_fields(p)["t"].dtype == np.float64
    p.write_bytes(header.encode() + body[:-5])
    with pytest.raises(DataFormatError, match=r"b\.pcd.*truncated binary"):
        read_pcd(p)


def test_xyz_only_gets_zero_intensity(tmp_path: Path) -> None:
    p = tmp_path / "xyz.pcd"
    p.write_text(
        "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n"
    )
    cloud = read_pcd(p)
    np.testing.assert_array_equal(cloud.intensity, [0.0])


def _random_cloud(n: int, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    xyz = (rng.normal(size=(n, 3)) * 30).astype(np.float32)
    return PointCloud(xyz, rng.uniform(0, 1, n).astype(np.float32), "lidar")


@pytest.mark.parametrize("binary", [False, True])
def test_round_trip(tmp_path: Path, binary: bool) -> None:
    cloud = _random_cloud(2000)
    p = tmp_path / "r.pcd"
    write_pcd(p, cloud, binary=binary)
    back = read_pcd(p)
    np.testing.assert_array_equal(back.xyz, cloud.xyz)  # 9 digits: float32 exact
    assert np.abs(back.intensity - cloud.intensity).max() <= 0.5 / 255 + 1e-6
    lines = p.read_bytes().split(b"\n")
    assert lines[2] == b"FIELDS x y z rgb" and lines[10] == (
        b"DATA binary" if binary else b"DATA ascii"
    )


def test_empty_round_trip(tmp_path: Path) -> None:
    empty = PointCloud(np.zeros((0, 3), np.float32), np.zeros(0, np.float32), "lidar")
    for binary in (False, True):
        p = tmp_path / f"e{binary}.pcd"
        write_pcd(p, empty, binary=binary)
        assert len(read_pcd(p)) == 0
    write_bin(tmp_path / "e.bin", empty)
    assert len(read_bin_points(tmp_path / "e.bin")) == 0


def test_bin_round_trip_and_bad_size(tmp_path: Path) -> None:
    cloud = _random_cloud(100, seed=1)
    p = tmp_path / "000001.bin"
    write_bin(p, cloud)
    assert p.stat().st_size == 100 * 16
    back = read_bin_points(p, frame_id="x")
    np.testing.assert_array_equal(back.xyz, cloud.xyz)
    np.testing.assert_array_equal(back.intensity, cloud.intensity)
    raw = read_bin(p)
    assert raw.shape == (100, 4) and raw.dtype == np.float32
    p.write_bytes(p.read_bytes()[:-4])
    with pytest.raises(DataFormatError, match=r"000001\.bin.*multiple of 16"):
        read_bin(p)


BAD_CASES = {
    "no_data_line": (OPEN3D_HEADER.format(n=1).replace("DATA ascii\n", ""), "DATA"),
    "no_fields": (
        OPEN3D_HEADER.format(n=1).replace("FIELDS x y z rgb\n", "") + "1 2 3 0\n",
        "FIELDS",
    ),
    "points_vs_width": (
        OPEN3D_HEADER.format(n=2).replace("WIDTH 2", "WIDTH 3") + "1 2 3 0\n1 2 3 0\n",
        "POINTS 2 != WIDTH 3",
    ),
    "fewer_rows": (OPEN3D_HEADER.format(n=3) + "1 2 3 0\n1 2 3 0\n", "2 rows but POINTS 3"),
    "cut_row": (OPEN3D_HEADER.format(n=2) + "1 2 3 0\n1 2", "malformed"),
    "non_numeric": (OPEN3D_HEADER.format(n=2) + "1 2 3 0\n1 abc 3 0\n", "non-numeric"),
    "size_count_mismatch": (
        OPEN3D_HEADER.format(n=1).replace("SIZE 4 4 4 4", "SIZE 4 4 4") + "1 2 3 0\n",
        "one entry per field",
    ),
    "bad_type": (
        OPEN3D_HEADER.format(n=1).replace("TYPE F F F F", "TYPE F F F Q") + "1 2 3 0\n",
        "TYPE Q",
    ),
    "compressed": (
        OPEN3D_HEADER.format(n=1).replace("DATA ascii", "DATA binary_compressed"),
        "binary_compressed",
    ),
    "no_x": (OPEN3D_HEADER.format(n=1).replace("FIELDS x y", "FIELDS a y") + "1 2 3 0\n", "'x'"),
    "bad_width": (
        OPEN3D_HEADER.format(n=1).replace("WIDTH 1", "WIDTH one") + "1 2 3 0\n",
        "integers",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_inputs_name_file_and_problem(tmp_path: Path, case: str) -> None:
    text, needle = BAD_CASES[case]
    p = tmp_path / f"{case}.pcd"
    p.write_text(text)
    with pytest.raises(DataFormatError) as e:
        read_pcd(p)
    assert str(p) in str(e.value)
    assert needle in str(e.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(DataFormatError, match=r"nope\.pcd: cannot read"):
        read_pcd(tmp_path / "nope.pcd")

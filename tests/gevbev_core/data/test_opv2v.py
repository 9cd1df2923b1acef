"""OPV2V reader and writer: hand-written files, write -> read round trips, bad inputs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from gevbev_core.data.bev_png import image_to_mask, mask_to_image
from gevbev_core.data.carla import carla_matrix_to_rep103, carla_pose_to_matrix
from gevbev_core.data.opv2v import (
    Opv2vScenario,
    label_of_obj_type,
    list_scenarios,
    read_data_protocol,
    read_hd_map,
    write_cav_frame,
    write_data_protocol,
    write_hd_map,
)
from gevbev_core.data.types import (
    LABEL_BUS,
    LABEL_CAR,
    LABEL_TRUCK,
    LABEL_UNKNOWN,
    LABEL_VAN,
    BevRaster,
    Boxes3D,
    CavFrame,
    GridSpec,
    PointCloud,
    lidar_frame_id,
)
from gevbev_core.errors import DataFormatError

CAMERA = """  cords:
  - 141.3
  - -388.6
  - 1.04
  - 0.07
  - 174.2
  - 0.21
  extrinsic:
  - - 1.0
    - 0.0
    - 0.0
    - -3.0
  - - 0.0
    - 1.0
    - 0.0
    - 0.0
  - - 0.0
    - 0.0
    - 1.0
    - 0.9
  - - 0.0
    - 0.0
    - 0.0
    - 1.0
  intrinsic:
  - - 335.6
    - 0.0
    - 400.0
  - - 0.0
    - 335.6
    - 300.0
  - - 0.0
    - 0.0
    - 1.0
"""

# Shaped like a real OPV2V file (block style, integer vehicle ids, four cameras).
FRAME_YAML = (
    "".join(f"camera{k}:\n{CAMERA}" for k in range(4))
    + """ego_speed: 18.0
lidar_pose:
- 10.0
- 20.0
- 2.0
- 0.0
- 90.0
- 0.0
plan_trajectory:
- - 140.0
  - -388.0
  - 87.0
predicted_ego_pos:
- 10.5
- 20.0
- 0.0
- 0.0
- 91.0
- 0.0
true_ego_pos:
- 10.0
- 20.0
- 0.0
- 0.0
- 90.0
- 0.0
vehicles:
  4796:
    angle:
    - 0.096
    - -177.86
    - 0.197
    center:
    - 0.0004
    - 0.0005
    - 0.71
    extent:
    - 2.45
    - 1.06
    - 0.75
    location:
    - 158.55
    - -385.75
    - 0.032
    speed: 19.47
  812:
    angle:
    - 0.0
    - 30.0
    - 0.0
    center:
    - 0.0
    - 0.0
    - 0.8
    extent:
    - 2.0
    - 1.0
    - 0.8
    location:
    - 5.0
    - 5.0
    - 0.0
    speed: 36.0
"""
)

PCD = """# .PCD v0.7 - Point Cloud Data file format
VERSION 0.7
FIELDS x y z rgb
SIZE 4 4 4 4
TYPE F F F F
COUNT 1 1 1 1
WIDTH 2
HEIGHT 1
VIEWPOINT 0 0 0 1 0 0 0
POINTS 2
DATA ascii
1 2 0.5 2.34180515e-38
-3 -4 -1.5 4.6836103e-39
"""


def _hand_scenario(root: Path) -> Path:
    s = root / "2021_08_23_21_47_19"
    for cav in ("641", "1045"):
        d = s / cav
        d.mkdir(parents=True)
        for ts in ("000068", "000070"):
            (d / f"{ts}.yaml").write_text(FRAME_YAML)
            (d / f"{ts}.pcd").write_text(PCD)
        (d / "000068_camera0.png").write_bytes(b"")  # ignored
    return s


def test_hand_written_frame(tmp_path: Path) -> None:
    sc = Opv2vScenario(_hand_scenario(tmp_path))
    assert sc.name == "2021_08_23_21_47_19"
    assert sc.cav_ids == ("1045", "641")  # string order, as OpenCOOD's sorted(os.listdir)
    assert sc.frame_indices == (68, 70)
    f = sc.read_cav_frame("641", 70)
    assert f.stamp_ns == 100_000_000  # ids 68 -> 70: two 0.05 s ticks and f.frame_index == 70
    # lidar_pose CARLA [10, 20, 2], yaw +90 -> REP-103 t (10, -20, 2), yaw -90 deg
    np.testing.assert_allclose(f.lidar_pose[:3, 3], [10, -20, 2])
    assert math.degrees(math.atan2(f.lidar_pose[1, 0], f.lidar_pose[0, 0])) == pytest.approx(-90)
    yaw_noisy = math.atan2(f.noisy_ego_pose[1, 0], f.noisy_ego_pose[0, 0])
    assert math.degrees(yaw_noisy) == pytest.approx(-91)
    # points: CARLA (1, 2, 0.5) -> sensor REP (1, -2, 0.5); red 255 -> 1.0, 51 -> 0.2
    assert f.points.frame_id == lidar_frame_id("641")
    np.testing.assert_array_equal(f.points.xyz, [[1, -2, 0.5], [-3, 4, -1.5]])
    np.testing.assert_allclose(f.points.intensity, [1.0, 0.2], rtol=1e-6)
    # ... and in the world: CARLA R(yaw 90) (1, 2) = (-2, 1) -> (8, 21, 2.5) -> REP (8, -21, 2.5)
    world = f.lidar_pose[:3, :3] @ f.points.xyz[0].astype(np.float64) + f.lidar_pose[:3, 3]
    np.testing.assert_allclose(world, [8, -21, 2.5], atol=1e-12)
    # speeds: km/h -> m/s
    assert f.ego_speed == pytest.approx(5.0)
    order = np.argsort(f.objects.ids)
    assert f.objects.ids[order].tolist() == [812, 4796]
    assert f.objects.frame_id == "map"
    b = f.objects.data[order]
    np.testing.assert_allclose(
        b[1],
        [158.5504, 385.7495, 0.742, 4.9, 2.12, 1.5, math.radians(177.86)],
        atol=1e-9,
    )
    np.testing.assert_allclose(b[0], [5, -5, 0.8, 4, 2, 1.6, math.radians(-30)], atol=1e-12)
    assert f.object_speeds is not None
    np.testing.assert_allclose(f.object_speeds[order], [10.0, 19.47 / 3.6])
    assert f.objects.labels.tolist() == [LABEL_CAR, LABEL_CAR]
    assert f.road is None and f.vehicles is None
    assert sc.hd_map() is None


def test_read_frame_and_iteration(tmp_path: Path) -> None:
    s = _hand_scenario(tmp_path)
    (s / "641" / "000070.yaml").unlink()  # this CAV misses one frame
    sc = Opv2vScenario(s)
    frames = list(sc)
    assert [fr.frame_index for fr in frames] == [68, 70]
    assert [c.cav_id for c in frames[0].cavs] == ["1045", "641"]
    assert [c.cav_id for c in frames[1].cavs] == ["1045"]
    assert frames[0].ego.cav_id == "1045" and frames[1].stamp_ns == 100_000_000
    with pytest.raises(DataFormatError, match="no frame 69"):
        sc.read_frame(69)
    assert list_scenarios(tmp_path) == [s]


def test_gevbev_bev_png_orientation(tmp_path: Path) -> None:
    s = _hand_scenario(tmp_path)
    img = np.zeros((500, 500, 3), np.uint8)
    img[0, 0, 2] = 255  # blue = road, front-left corner
    img[250, 100, 1] = 255  # green = vehicle: x in [-0.2, 0), y in [29.8, 30)
    Image.fromarray(img).save(s / "641" / "000068_bev.png")
    f = Opv2vScenario(s).read_cav_frame("641", 68)
    assert f.road is not None and f.vehicles is not None
    g = f.road.grid
    assert (g.width, g.height, g.resolution, g.origin_x) == (500, 500, 0.2, -50.0)
    assert f.road.frame_id == f.points.frame_id
    (cell,), _ = g.cell_of(np.array([[49.9, 49.9]]))
    assert np.flatnonzero(f.road.mask).tolist() == [cell]
    (cell,), _ = g.cell_of(np.array([[-0.1, 29.9]]))
    assert np.flatnonzero(f.vehicles.mask).tolist() == [cell]


def test_cobevt_bev_pngs(tmp_path: Path) -> None:
    s = _hand_scenario(tmp_path)
    extra = tmp_path / "additional" / s.name / "641"
    extra.mkdir(parents=True)
    static = np.zeros((256, 256, 3), np.uint8)
    static[0, 255] = 255  # front-right corner
    Image.fromarray(static).save(extra / "000068_bev_static.png")
    dynamic = np.zeros((256, 256, 3), np.uint8)
    dynamic[255, 0, 0] = 200  # rear-left corner, one channel is enough
    Image.fromarray(dynamic).save(s / "641" / "000068_bev_dynamic.png")
    f = Opv2vScenario(s, additional_dir=tmp_path / "additional" / s.name).read_cav_frame("641", 68)
    assert f.road is not None and f.vehicles is not None
    assert f.road.grid.resolution == pytest.approx(100 / 256)
    (cell,), _ = f.road.grid.cell_of(np.array([[49.9, -49.9]]))
    assert np.flatnonzero(f.road.mask).tolist() == [cell]
    (cell,), _ = f.road.grid.cell_of(np.array([[-49.9, 49.9]]))
    assert np.flatnonzero(f.vehicles.mask).tolist() == [cell]


def test_image_mask_layout_matches_slow_reference() -> None:
    rng = np.random.default_rng(0)
    mask = rng.random((8, 8)) < 0.3
    img = mask_to_image(mask)
    res, ext = 12.5, 50.0  # 8 cells over +-50 m
    for i in range(8):
        for j in range(8):
            x = ext - (i + 0.5) * res  # row 0 = front
            y = ext - (j + 0.5) * res  # col 0 = left
            r, c = int((y + ext) // res), int((x + ext) // res)
            assert img[i, j] == mask[r, c]
    np.testing.assert_array_equal(image_to_mask(img), mask)


def _random_frame(rng: np.random.Generator, cav_id: str, idx: int, n_obj: int) -> CavFrame:
    def pose() -> np.ndarray:
        p = [*rng.uniform(-300, 300, 2), rng.uniform(0, 3)]
        p += [rng.uniform(-5, 5), rng.uniform(-180, 180), rng.uniform(-5, 5)]
        return carla_matrix_to_rep103(carla_pose_to_matrix(p))

    n_pts = 500
    fid = lidar_frame_id(cav_id)
    pts = PointCloud(
        (rng.normal(size=(n_pts, 3)) * 20).astype(np.float32),
        rng.uniform(0, 1, n_pts).astype(np.float32),
        fid,
    )
    boxes = np.c_[
        rng.uniform(-300, 300, (n_obj, 2)),
        rng.uniform(0, 2, n_obj),
        rng.uniform(1, 6, (n_obj, 3)),
        rng.uniform(-np.pi, np.pi, n_obj),
    ]
    ids = rng.choice(10_000, n_obj, replace=False).astype(np.int64)
    labels = rng.choice([LABEL_CAR, LABEL_TRUCK, LABEL_VAN, LABEL_BUS], n_obj).astype(np.uint8)
    grid = GridSpec.centered(50.0, 0.2)
    return CavFrame(
        cav_id=cav_id,
        frame_index=idx,
        stamp_ns=0,
        lidar_pose=pose(),
        points=pts,
        objects=Boxes3D(boxes, "map", ids, labels),
        true_ego_pose=pose(),
        noisy_ego_pose=pose(),
        ego_speed=float(rng.uniform(0, 20)),
        road=BevRaster(rng.random((500, 500)) < 0.4, grid, fid),
        vehicles=BevRaster(rng.random((500, 500)) < 0.1, grid, fid),
        object_speeds=rng.uniform(0, 30, n_obj),
    )


@pytest.mark.parametrize("fmt", ["pcd", "bin"])
def test_write_read_round_trip(tmp_path: Path, fmt: str) -> None:
    rng = np.random.default_rng(7)
    written = {
        (c, i): _random_frame(rng, c, i, n) for c, n in (("7", 6), ("12", 0)) for i in (100, 102)
    }
    for f in written.values():
        write_cav_frame(tmp_path, f, points_format=fmt)  # type: ignore[arg-type]
    sc = Opv2vScenario(tmp_path)
    assert sc.cav_ids == ("12", "7") and sc.frame_indices == (100, 102)
    for (c, i), w in written.items():
        r = sc.read_cav_frame(c, i)
        assert r.stamp_ns == (i - 100) * 50_000_000
        for name in ("lidar_pose", "true_ego_pose", "noisy_ego_pose"):
            np.testing.assert_allclose(getattr(r, name), getattr(w, name), atol=1e-9)
        np.testing.assert_array_equal(r.points.xyz, w.points.xyz)
        tol = 0.5 / 255 + 1e-6 if fmt == "pcd" else 0.0
        assert np.abs(r.points.intensity - w.points.intensity).max() <= tol
        o_r, o_w = np.argsort(r.objects.ids), np.argsort(w.objects.ids)
        np.testing.assert_array_equal(r.objects.ids[o_r], w.objects.ids[o_w])
        np.testing.assert_array_equal(r.objects.labels[o_r], w.objects.labels[o_w])
        np.testing.assert_allclose(r.objects.data[o_r], w.objects.data[o_w], atol=1e-9)
        assert r.object_speeds is not None and w.object_speeds is not None
        np.testing.assert_allclose(r.object_speeds[o_r], w.object_speeds[o_w], atol=1e-9)
        assert r.ego_speed == pytest.approx(w.ego_speed)
        assert r.road is not None and w.road is not None and r.vehicles is not None
        assert w.vehicles is not None
        np.testing.assert_array_equal(r.road.mask, w.road.mask)
        np.testing.assert_array_equal(r.vehicles.mask, w.vehicles.mask)
        assert r.road.grid == w.road.grid


def test_written_yaml_is_opv2v_shaped(tmp_path: Path) -> None:
    f = _random_frame(np.random.default_rng(3), "5", 42, 3)
    write_cav_frame(tmp_path, f)
    text = (tmp_path / "5" / "000042.yaml").read_text()
    assert "[" not in text  # block style
    doc = yaml.safe_load(text)
    assert {f"camera{k}" for k in range(4)} <= doc.keys()
    for k in range(4):
        cam = doc[f"camera{k}"]
        assert len(cam["cords"]) == 6
        assert np.asarray(cam["extrinsic"]).shape == (4, 4)
        assert np.asarray(cam["intrinsic"]).shape == (3, 3)
    assert all(isinstance(k, int) for k in doc["vehicles"])
    v = next(iter(doc["vehicles"].values()))
    assert {"angle", "center", "extent", "location", "speed"} <= v.keys()
    assert np.asarray(doc["plan_trajectory"]).shape[1] == 3
    assert doc["ego_speed"] == pytest.approx(f.ego_speed * 3.6)
    # PCD holds CARLA points: y mirrored
    lines = (tmp_path / "5" / "000042.pcd").read_text().splitlines()
    x, y, _, _ = (float(v) for v in lines[11].split())
    assert np.float32(x) == f.points.xyz[0, 0] and np.float32(-y) == f.points.xyz[0, 1]
    assert (tmp_path / "5" / "000042_bev.png").exists()


def test_writer_moves_sensor_frame_boxes_to_map(tmp_path: Path) -> None:
    f = _random_frame(np.random.default_rng(4), "5", 1, 2)
    # upright sensor: Boxes3D.transformed keeps boxes upright, exact only without tilt
    upright = carla_matrix_to_rep103(carla_pose_to_matrix([30.0, -4.0, 1.9, 0.0, 75.0, 0.0]))
    in_sensor = f.objects.transformed(np.linalg.inv(upright), f.points.frame_id)
    g = CavFrame(
        **{
            **f.__dict__,
            "lidar_pose": upright,
            "objects": in_sensor,
            "road": None,
            "vehicles": None,
        }
    )
    write_cav_frame(tmp_path, g)
    r = Opv2vScenario(tmp_path).read_cav_frame("5", 1)
    o_r, o_f = np.argsort(r.objects.ids), np.argsort(f.objects.ids)
    np.testing.assert_allclose(r.objects.data[o_r], f.objects.data[o_f], atol=1e-9)
    assert r.road is None and not (tmp_path / "5" / "000001_bev.png").exists()


def test_writer_rejects_bad_ids_and_speeds(tmp_path: Path) -> None:
    f = _random_frame(np.random.default_rng(5), "5", 1, 2)
    dup = Boxes3D(f.objects.data, "map", np.array([3, 3]), f.objects.labels)
    with pytest.raises(ValueError, match="unique"):
        write_cav_frame(tmp_path, CavFrame(**{**f.__dict__, "objects": dup}))
    with pytest.raises(ValueError, match="object_speeds"):
        write_cav_frame(tmp_path, f, object_speeds=np.zeros(5))


def test_data_protocol_and_hd_map(tmp_path: Path) -> None:
    write_data_protocol(tmp_path, town="Town05", cav_ids=["641", "1045"], background_vehicles=30)
    proto = read_data_protocol(tmp_path)
    assert proto is not None
    assert proto["world"]["town"] == "Town05"
    assert proto["vehicle_base"]["sensing"]["perception"]["lidar"]["channels"] == 64
    assert proto["scenario"]["background_traffic"]["vehicle_num"] == 30
    assert read_data_protocol(tmp_path / "none") is None
    grid = GridSpec(0.5, 40, 30, -100.0, 250.0)
    mask = np.zeros((30, 40), bool)
    (cell,), _ = grid.cell_of(np.array([[-99.9, 250.1]]))  # lower-left cell
    mask.flat[cell] = True
    mask[29, 39] = True
    write_hd_map(tmp_path, BevRaster(mask, grid, "map"))
    png = np.asarray(Image.open(tmp_path / "hd_map.png"))
    assert png.shape == (30, 40) and png[29, 0] == 255 and png[0, 39] == 255  # row 0 = top
    back = read_hd_map(tmp_path)
    assert back is not None and back.grid == grid and back.frame_id == "map"
    np.testing.assert_array_equal(back.mask, mask)
    with pytest.raises(ValueError, match="'map'"):
        write_hd_map(tmp_path, BevRaster(mask, grid, "lidar"))


def test_labels_of_obj_type() -> None:
    names = ["Car", "van", "Pickup Truck", "Semi-truck", "Bus", "Pedestrian"]
    assert [label_of_obj_type(n) for n in names] == [
        LABEL_CAR,
        LABEL_VAN,
        LABEL_TRUCK,
        LABEL_TRUCK,
        LABEL_BUS,
        LABEL_UNKNOWN,
    ]


BAD_YAML = {
    "missing_extent": (
        lambda t: t.replace("    extent:\n    - 2.45\n    - 1.06\n    - 0.75\n", ""),
        "vehicles.4796.extent: missing key",
    ),
    "non_numeric": (lambda t: t.replace("- 158.55", "- abc"), "vehicles.4796.location[0]"),
    "short_vector": (lambda t: t.replace("    - -177.86\n", ""), "vehicles.4796.angle"),
    "no_lidar_pose": (lambda t: t.replace("lidar_pose:", "lidar_posex:"), "lidar_pose: missing"),
    "bool_speed": (lambda t: t.replace("ego_speed: 18.0", "ego_speed: true"), "ego_speed"),
    "bad_id": (lambda t: t.replace("  812:", "  car812:"), "vehicle ids must be integers"),
    "not_yaml": (lambda t: t + "\n  - : [\n", "not valid YAML"),
}


@pytest.mark.parametrize("case", sorted(BAD_YAML))
def test_bad_yaml_names_file_and_key(tmp_path: Path, case: str) -> None:
    s = _hand_scenario(tmp_path)
    edit, needle = BAD_YAML[case]
    p = s / "641" / "000068.yaml"
    p.write_text(edit(FRAME_YAML))
    with pytest.raises(DataFormatError) as e:
        Opv2vScenario(s).read_cav_frame("641", 68)
    assert str(p) in str(e.value) and needle in str(e.value)


def test_missing_points_and_folders(tmp_path: Path) -> None:
    s = _hand_scenario(tmp_path)
    (s / "641" / "000068.pcd").unlink()
    with pytest.raises(DataFormatError, match=r"641/000068\.pcd: missing point file"):
        Opv2vScenario(s).read_cav_frame("641", 68)
    with pytest.raises(DataFormatError, match="no CAV '9'"):
        Opv2vScenario(s).read_cav_frame("9", 68)
    with pytest.raises(DataFormatError, match="does not exist"):
        Opv2vScenario(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataFormatError, match="no CAV folder"):
        Opv2vScenario(tmp_path / "empty")

"""OPV2V scenario folders: read / write CAV frames, data_protocol.yaml, the HD map (REP-103)."""

# Layout: <split>/<scenario>/<cav_id>/<ts:06d>.yaml | .pcd | .bin | _bev.png, plus
# <scenario>/data_protocol.yaml and our hd_map.png/.yaml (see bev_png). CAV ids sort as strings
# (OpenCOOD's sorted(os.listdir)); the ego is the first. Files hold CARLA (left-handed) values;
# everything this module returns is REP-103 (carla.py does the mirroring):
#   lidar_pose / true_ego_pos / predicted_ego_pos -> 4x4 pose -> world "map";
#   points in the sensor frame lidar_frame_id(cav_id); vehicles -> Boxes3D in "map"
#   (centre location + center, sizes 2 * extent, yaw_rep = -yaw_carla); ego_speed and
#   vehicle speed are km/h in the files, m/s in CavFrame. A vehicle without `speed` gets NaN.
# Frames are stamped stamp_from_frame_index(ts, first ts of the ego).

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from numpy.typing import NDArray

from gevbev_core.data.bev_png import (
    read_cobevt_bev_png,
    read_gevbev_bev_png,
    read_hd_map,
    write_gevbev_bev_png,
    write_hd_map,
)
from gevbev_core.data.carla import (
    CarlaVehicles,
    boxes_to_carla_vehicles,
    carla_matrix_to_rep103,
    carla_points_to_rep103,
    carla_pose_to_matrix,
    carla_vehicles_to_boxes,
    matrix_to_carla_pose,
    rep103_matrix_to_carla,
    rep103_points_to_carla,
)
from gevbev_core.data.pcd import read_bin_points, read_pcd, write_bin, write_pcd
from gevbev_core.data.types import (
    F64,
    FRAME_TICK_NS,
    LABEL_BUS,
    LABEL_CAR,
    LABEL_NAMES,
    LABEL_TRUCK,
    LABEL_UNKNOWN,
    LABEL_VAN,
    BevRaster,
    Boxes3D,
    CavFrame,
    PointCloud,
    ScenarioFrame,
    lidar_frame_id,
    stamp_from_frame_index,
)
from gevbev_core.errors import DataFormatError

__all__ = [
    "KMH_PER_MS",
    "LidarSetup",
    "Opv2vScenario",
    "YamlDoc",
    "label_of_obj_type",
    "list_scenarios",
    "parse_vehicles",
    "read_data_protocol",
    "read_hd_map",
    "write_cav_frame",
    "write_data_protocol",
    "write_hd_map",
]

KMH_PER_MS = 3.6
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
_YAML_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
# Camera mounts relative to the LiDAR [x, y, z, roll, yaw, pitch] (CARLA, deg): front, right,
# left, back, like OPV2V's rig. No images exist; the keys are there for tools that expect them.
_CAMERA_MOUNTS = (
    (2.5, 0.0, -0.9, 0.0, 0.0, 0.0),
    (0.0, 0.3, -0.1, 0.0, 100.0, 0.0),
    (0.0, -0.3, -0.1, 0.0, -100.0, 0.0),
    (-2.0, 0.0, -0.4, 0.0, 180.0, 0.0),
)
_CAMERA_INTRINSIC = [
    [335.639, 0.0, 400.0],
    [0.0, 335.639, 300.0],
    [0.0, 0.0, 1.0],
]  # 800x600, 100°


class YamlDoc:
    """A parsed YAML file with typed getters whose errors name the file and the key path."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            with path.open("rb") as f:
                data = yaml.load(f, Loader=_YAML_LOADER)
        except OSError as e:
            raise DataFormatError(f"{path}: cannot read ({e.strerror})") from e
        except yaml.YAMLError as e:
            raise DataFormatError(f"{path}: not valid YAML ({e})") from e
        if not isinstance(data, dict):
            raise DataFormatError(f"{path}: expected a mapping at the top level")
        self.data: dict[Any, Any] = data

    def fail(self, where: str, what: str) -> DataFormatError:
        return DataFormatError(f"{self.path}: {where}: {what}")

    def get(self, node: Mapping[Any, Any], key: str, where: str) -> Any:
        if key not in node:
            raise self.fail(f"{where}{key}", "missing key")
        return node[key]

    def num(self, value: Any, where: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float | str):
            raise self.fail(where, f"expected a number, got {value!r}")
        try:
            return float(value)  # strings too: PyYAML reads "1e-05" (no dot) as a string
        except ValueError:
            raise self.fail(where, f"expected a number, got {value!r}") from None

    def vec(self, value: Any, n: int, where: str) -> F64:
        if not isinstance(value, list | tuple) or len(value) != n:
            raise self.fail(where, f"expected a list of {n} numbers, got {value!r}")
        return np.array([self.num(v, f"{where}[{i}]") for i, v in enumerate(value)])

    def matrix(self, value: Any, rows: int, cols: int, where: str) -> F64:
        if not isinstance(value, list | tuple) or len(value) != rows:
            raise self.fail(where, f"expected a {rows}x{cols} matrix, got {value!r}")
        return np.stack([self.vec(r, cols, f"{where}[{i}]") for i, r in enumerate(value)])


def label_of_obj_type(obj_type: str) -> int:
    """LABEL_* of a dataset class name ("Car", "Pickup Truck", "bus", ...); unknown -> 255."""
    s = obj_type.lower()
    for word, label in (("bus", LABEL_BUS), ("truck", LABEL_TRUCK), ("van", LABEL_VAN)):
        if word in s:
            return label
    return LABEL_CAR if "car" in s else LABEL_UNKNOWN


@dataclass(frozen=True)
class _Objects:
    vehicles: CarlaVehicles
    ids: NDArray[np.int64]
    labels: NDArray[np.uint8]
    speeds_kmh: F64


def parse_vehicles(doc: YamlDoc, node: Any, where: str = "vehicles") -> _Objects:
    """The `vehicles` mapping {int id: {location, center, angle, extent, [speed, obj_type]}}."""
    if node is None:
        node = {}
    if not isinstance(node, dict):
        raise doc.fail(
            where, f"expected a mapping of vehicle id -> entry, got {type(node).__name__}"
        )
    n = len(node)
    cols = {k: np.zeros((n, 3)) for k in ("location", "center", "angle", "extent")}
    ids = np.zeros(n, np.int64)
    labels = np.full(n, LABEL_CAR, np.uint8)
    speeds = np.full(n, np.nan)
    for i, (vid, entry) in enumerate(node.items()):
        w = f"{where}.{vid}."
        try:
            ids[i] = int(vid)
        except (TypeError, ValueError):
            raise doc.fail(f"{where}.{vid}", "vehicle ids must be integers") from None
        if not isinstance(entry, dict):
            raise doc.fail(f"{where}.{vid}", "expected a mapping")
        for k, arr in cols.items():
            arr[i] = doc.vec(doc.get(entry, k, w), 3, w + k)
        if "speed" in entry:
            speeds[i] = doc.num(entry["speed"], w + "speed")
        if "obj_type" in entry:
            labels[i] = label_of_obj_type(str(entry["obj_type"]))
    if (cols["extent"] < 0).any():
        raise doc.fail(where, "negative extent (half sizes must be >= 0)")
    v = CarlaVehicles(cols["location"], cols["center"], cols["angle"], cols["extent"])
    return _Objects(v, ids, labels, speeds)


def _carla_pose6(doc: YamlDoc, key: str) -> F64:
    return carla_matrix_to_rep103(
        carla_pose_to_matrix(doc.vec(doc.get(doc.data, key, ""), 6, key))
    )


class Opv2vScenario:
    """One OPV2V scenario folder. Frames come back in REP-103.

    additional_dir: the matching scenario folder of CoBEVT's "additional" tree (holding
    <cav>/<ts>_bev_static.png / _bev_dynamic.png), when those images are not in the CAV folders.
    center_in_vehicle_frame: see carla_vehicles_to_boxes (default: OpenCOOD's world-axis sum).
    """

    #: nanoseconds per frame-id step: OPV2V ids count 0.05 s CARLA ticks (LiDAR every 2nd tick)
    frame_tick_ns: int = FRAME_TICK_NS

    def __init__(
        self,
        scenario_dir: str | Path,
        *,
        additional_dir: str | Path | None = None,
        center_in_vehicle_frame: bool = False,
    ) -> None:
        self.path = Path(scenario_dir)
        if not self.path.is_dir():
            raise DataFormatError(f"{self.path}: scenario folder does not exist")
        self.additional_dir = Path(additional_dir) if additional_dir is not None else None
        self.center_in_vehicle_frame = center_in_vehicle_frame
        self._frames: dict[str, list[int]] = {}
        for d in sorted(p for p in self.path.iterdir() if p.is_dir()):
            idx = sorted(int(f.stem) for f in d.glob("*.yaml") if f.stem.isdigit())
            if idx:
                self._frames[d.name] = idx
        if not self._frames:
            raise DataFormatError(f"{self.path}: no CAV folder with <frame>.yaml files")
        self.cav_ids: tuple[str, ...] = tuple(sorted(self._frames))
        self.frame_indices: tuple[int, ...] = tuple(self._frames[self.cav_ids[0]])

    @property
    def name(self) -> str:
        return self.path.name

    def __len__(self) -> int:
        return len(self.frame_indices)

    def cav_frame_indices(self, cav_id: str) -> tuple[int, ...]:
        return tuple(self._frames[cav_id])

    def stamp_ns(self, frame_index: int) -> int:
        return stamp_from_frame_index(frame_index, self.frame_indices[0], self.frame_tick_ns)

    def _file(self, cav_id: str, frame_index: int, suffix: str) -> Path:
        return self.path / cav_id / f"{frame_index:06d}{suffix}"

    def _points(self, cav_id: str, frame_index: int, frame_id: str) -> PointCloud:
        pcd, binf = (
            self._file(cav_id, frame_index, ".pcd"),
            self._file(cav_id, frame_index, ".bin"),
        )
        if pcd.exists():
            cloud = read_pcd(pcd, frame_id=frame_id)
        elif binf.exists():
            cloud = read_bin_points(binf, frame_id=frame_id)
        else:
            raise DataFormatError(f"{pcd}: missing point file (neither .pcd nor .bin exists)")
        return self._points_to_rep103(cloud)

    def _points_to_rep103(self, cloud: PointCloud) -> PointCloud:
        xyz = np.asarray(carla_points_to_rep103(cloud.xyz), np.float32)
        return PointCloud(xyz, cloud.intensity, cloud.frame_id)

    def _bev(self, cav_id: str, frame_index: int, fid: str) -> tuple[BevRaster | None, ...]:
        gev = self._file(cav_id, frame_index, "_bev.png")
        if gev.exists():
            return read_gevbev_bev_png(gev, fid)
        road = vehicles = None
        ts = f"{frame_index:06d}"
        bases = [self.path / cav_id]
        if self.additional_dir is not None:
            bases.append(self.additional_dir / cav_id)
        for base in bases:
            static, dynamic = base / f"{ts}_bev_static.png", base / f"{ts}_bev_dynamic.png"
            if road is None and static.exists():
                road = read_cobevt_bev_png(static, fid)
            if vehicles is None and dynamic.exists():
                vehicles = read_cobevt_bev_png(dynamic, fid)
        return road, vehicles

    def read_cav_frame(self, cav_id: str, frame_index: int) -> CavFrame:
        """One CAV's frame: pose, points, boxes in "map", speeds, optional BEV ground truth."""
        if cav_id not in self._frames:
            raise DataFormatError(
                f"{self.path}: no CAV {cav_id!r} (have {', '.join(self.cav_ids)})"
            )
        doc = YamlDoc(self._file(cav_id, frame_index, ".yaml"))
        return self._parse_frame(doc, cav_id, frame_index)

    def _parse_frame(self, doc: YamlDoc, cav_id: str, frame_index: int) -> CavFrame:
        fid = lidar_frame_id(cav_id)
        lidar_pose = _carla_pose6(doc, "lidar_pose")
        objs = parse_vehicles(doc, doc.get(doc.data, "vehicles", ""))
        boxes = carla_vehicles_to_boxes(
            objs.vehicles, center_in_vehicle_frame=self.center_in_vehicle_frame
        )
        road, vehicles = self._bev(cav_id, frame_index, fid)
        return CavFrame(
            cav_id=cav_id,
            frame_index=frame_index,
            stamp_ns=self.stamp_ns(frame_index),
            lidar_pose=lidar_pose,
            points=self._points(cav_id, frame_index, fid),
            objects=Boxes3D(boxes, "map", objs.ids, objs.labels),
            true_ego_pose=_carla_pose6(doc, "true_ego_pos"),
            noisy_ego_pose=_carla_pose6(doc, "predicted_ego_pos"),
            ego_speed=doc.num(doc.get(doc.data, "ego_speed", ""), "ego_speed") / KMH_PER_MS,
            road=road,
            vehicles=vehicles,
            object_speeds=objs.speeds_kmh / KMH_PER_MS,
        )

    def read_frame(self, frame_index: int) -> ScenarioFrame:
        """All CAVs that have this frame, ego first."""
        if frame_index not in self._frames[self.cav_ids[0]]:
            raise DataFormatError(
                f"{self.path}: the ego {self.cav_ids[0]} has no frame {frame_index}"
            )
        cavs = tuple(
            self.read_cav_frame(c, frame_index)
            for c in self.cav_ids
            if frame_index in self._frames[c]
        )
        return ScenarioFrame(self.name, frame_index, self.stamp_ns(frame_index), cavs)

    def __iter__(self) -> Iterator[ScenarioFrame]:
        for i in self.frame_indices:
            yield self.read_frame(i)

    def hd_map(self) -> BevRaster | None:
        return read_hd_map(self.path)


def list_scenarios(split_dir: str | Path) -> list[Path]:
    """Sorted scenario folders of a split folder (train / validate / test)."""
    d = Path(split_dir)
    if not d.is_dir():
        raise DataFormatError(f"{d}: split folder does not exist")
    return sorted(p for p in d.iterdir() if p.is_dir())


# ----------------------------------------------------------------------------- writing


def _pose6(t_rep: F64) -> list[float]:
    return [float(v) for v in matrix_to_carla_pose(rep103_matrix_to_carla(t_rep))]


def _floats(a: NDArray[np.floating]) -> Any:
    return np.asarray(a, np.float64).tolist()


def _cameras(lidar_carla: F64) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, mount in enumerate(_CAMERA_MOUNTS):
        t_mount = carla_pose_to_matrix(mount)
        out[f"camera{k}"] = {
            "cords": [float(v) for v in matrix_to_carla_pose(lidar_carla @ t_mount)],
            # lidar -> camera (CARLA axes), OpenCOOD's x1_to_x2(lidar_pose, camera_pose)
            "extrinsic": _floats(np.linalg.inv(t_mount)),
            "intrinsic": _CAMERA_INTRINSIC,
        }
    return out


def _plan(ego_carla: F64, speed_ms: float) -> list[list[float]]:
    # Straight-line extrapolation of the ego, 0.5 s apart over 5 s: [x, y, speed km/h].
    heading = ego_carla[:2, 0] / max(float(np.linalg.norm(ego_carla[:2, 0])), 1e-9)
    t = np.arange(1, 11) * 0.5
    xy = ego_carla[:2, 3] + np.outer(t * speed_ms, heading)
    return [[float(x), float(y), speed_ms * KMH_PER_MS] for x, y in xy]


def write_cav_frame(
    scenario_dir: str | Path,
    frame: CavFrame,
    *,
    points_format: Literal["pcd", "bin"] = "pcd",
    object_speeds: NDArray[np.floating] | None = None,
) -> None:
    """Write one CAV frame as <scenario_dir>/<cav_id>/<ts>.pcd|.bin, .yaml and _bev.png.

    frame.points must be in the sensor frame and frame.objects in "map" (or in the sensor
    frame, then moved with lidar_pose); the files get CARLA values. object_speeds (m/s, one per
    box) overrides frame.object_speeds; unknown speeds are written as 0. Object ids must be
    unique and >= 0 (they become the integer YAML keys); non-car labels add `obj_type`.
    """
    d = Path(scenario_dir) / frame.cav_id
    d.mkdir(parents=True, exist_ok=True)
    ts = f"{frame.frame_index:06d}"
    objects = frame.objects
    if objects.frame_id != "map":
        if objects.frame_id != frame.points.frame_id:
            raise ValueError(
                f"objects must be in 'map' or the sensor frame, got {objects.frame_id!r}"
            )
        objects = objects.transformed(frame.lidar_pose, "map")
    n = len(objects)
    ids = objects.ids
    if n and (ids.min() < 0 or np.unique(ids).size != n):
        raise ValueError(
            f"write_cav_frame: object ids must be unique and >= 0, got {ids.tolist()}"
        )
    speeds = object_speeds if object_speeds is not None else frame.object_speeds
    speeds = np.zeros(n) if speeds is None else np.nan_to_num(np.asarray(speeds, np.float64))
    if speeds.shape != (n,):
        raise ValueError(f"object_speeds must be [{n}], got {speeds.shape}")
    cv = boxes_to_carla_vehicles(objects.data)
    vehicles: dict[int, Any] = {}
    for i in range(n):
        entry: dict[str, Any] = {
            "angle": _floats(cv.angle[i]),
            "center": _floats(cv.center[i]),
            "extent": _floats(cv.extent[i]),
            "location": _floats(cv.location[i]),
            "speed": float(speeds[i] * KMH_PER_MS),
        }
        if int(objects.labels[i]) != LABEL_CAR:
            entry["obj_type"] = LABEL_NAMES.get(int(objects.labels[i]), "unknown").capitalize()
        vehicles[int(ids[i])] = entry
    lidar_carla = rep103_matrix_to_carla(frame.lidar_pose)
    ego_carla = rep103_matrix_to_carla(frame.true_ego_pose)
    doc: dict[str, Any] = {
        **_cameras(lidar_carla),
        "ego_speed": float(frame.ego_speed * KMH_PER_MS),
        "lidar_pose": _pose6(frame.lidar_pose),
        "plan_trajectory": _plan(ego_carla, float(frame.ego_speed)),
        "predicted_ego_pos": _pose6(frame.noisy_ego_pose),
        "true_ego_pos": _pose6(frame.true_ego_pose),
        "vehicles": vehicles,
    }
    text = yaml.dump(doc, Dumper=_YAML_DUMPER, default_flow_style=False, sort_keys=True)
    (d / f"{ts}.yaml").write_text(text)
    xyz = np.asarray(rep103_points_to_carla(frame.points.xyz), np.float32)
    cloud = PointCloud(xyz, frame.points.intensity, frame.points.frame_id)
    if points_format == "pcd":
        write_pcd(d / f"{ts}.pcd", cloud)
    elif points_format == "bin":
        write_bin(d / f"{ts}.bin", cloud)
    else:
        raise ValueError(f"points_format must be 'pcd' or 'bin', got {points_format!r}")
    if frame.road is not None or frame.vehicles is not None:
        write_gevbev_bev_png(d / f"{ts}_bev.png", frame.road, frame.vehicles)


@dataclass(frozen=True)
class LidarSetup:
    """The LiDAR block of data_protocol.yaml. Defaults: OPV2V's 64-beam CARLA ray-cast LiDAR
    as OPV2V records it (gevbev_core.data.synth.lidar.CarlaLidar). None: not written;
    sensor_model is gevbev's addition (which synthetic sensor model made the points)."""

    channels: int = 64
    range: float = 120.0
    points_per_second: int = 1_300_000
    rotation_frequency: float = 20.0
    upper_fov: float = 2.0
    lower_fov: float = -25.0
    dropoff_general_rate: float = 0.1
    dropoff_intensity_limit: float | None = 0.7
    dropoff_zero_intensity: float | None = 0.15
    noise_stddev: float = 0.02
    sensor_model: str | None = None


def write_data_protocol(
    scenario_dir: str | Path,
    *,
    town: str,
    cav_ids: Sequence[str],
    background_vehicles: int,
    seed: int = 0,
    lidar: LidarSetup = LidarSetup(),
    description: str = "",
) -> None:
    """Write <scenario_dir>/data_protocol.yaml.

    Keys written (a plausible subset of OPV2V's): description; world {town, seed, sync_mode,
    fixed_delta_seconds}; vehicle_base.sensing.perception {lidar {LidarSetup's fields that are
    not None}, camera {num}}; scenario {town, single_cav_list [{id}], background_traffic
    {vehicle_num}}.
    """
    d = Path(scenario_dir)
    d.mkdir(parents=True, exist_ok=True)
    doc = {
        "description": description,
        "world": {"town": town, "seed": seed, "sync_mode": True, "fixed_delta_seconds": 0.05},
        "vehicle_base": {
            "sensing": {
                "perception": {
                    "lidar": {
                        k: getattr(lidar, k)
                        for k in lidar.__dataclass_fields__
                        if getattr(lidar, k) is not None
                    },
                    "camera": {"num": len(_CAMERA_MOUNTS)},
                }
            }
        },
        "scenario": {
            "town": town,
            "single_cav_list": [{"id": str(c)} for c in cav_ids],
            "background_traffic": {"vehicle_num": int(background_vehicles)},
        },
    }
    text = yaml.dump(doc, Dumper=_YAML_DUMPER, default_flow_style=False, sort_keys=True)
    (d / "data_protocol.yaml").write_text(text)


def read_data_protocol(scenario_dir: str | Path) -> dict[str, Any] | None:
    """The scenario's data_protocol.yaml as a dict, or None when absent."""
    p = Path(scenario_dir) / "data_protocol.yaml"
    return YamlDoc(p).data if p.exists() else None

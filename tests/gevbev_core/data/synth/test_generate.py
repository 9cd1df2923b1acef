"""generate(): OPV2V layout, byte-identical output per seed, read back by Opv2vScenario."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gevbev_core.data.opv2v import Opv2vScenario, read_data_protocol
from gevbev_core.data.synth import FRAME_STEP, generate, make_scenario, render_frame
from gevbev_core.errors import ConfigError


def _tree(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth_a")
    generate(out, scenarios=1, frames=2, cavs=2, seed=11, beams=32, progress=False)
    return out


def test_layout_and_determinism(tiny: Path, tmp_path: Path) -> None:
    (scen,) = sorted((tiny / "train").iterdir())
    assert len(scen.name) == 19 and scen.name.startswith("2021_")
    cavs = sorted(p.name for p in scen.iterdir() if p.is_dir())
    assert len(cavs) == 2 and all(c.isdigit() for c in cavs)
    files = sorted(p.name for p in (scen / cavs[0]).iterdir())
    ts = sorted({f[:6] for f in files})
    assert len(ts) == 2 and int(ts[1]) - int(ts[0]) == FRAME_STEP
    assert {f"{ts[0]}.pcd", f"{ts[0]}.yaml", f"{ts[0]}_bev.png"} <= set(files)
    proto = read_data_protocol(scen)
    assert proto is not None
    assert [c["id"] for c in proto["scenario"]["single_cav_list"]] == cavs
    # The default sensor is CARLA's ray-cast LiDAR, its attributes written as OPV2V records them.
    lidar = proto["vehicle_base"]["sensing"]["perception"]["lidar"]
    assert lidar == {
        "channels": 32,
        "range": 120.0,
        "points_per_second": 650_240,
        "rotation_frequency": 20.0,
        "upper_fov": 10.67,
        "lower_fov": -30.67,
        "dropoff_general_rate": 0.1,
        "dropoff_intensity_limit": 0.7,
        "dropoff_zero_intensity": 0.15,
        "noise_stddev": 0.02,
        "sensor_model": "carla",
    }
    again = tmp_path / "b"
    generate(again, scenarios=1, frames=2, cavs=2, seed=11, beams=32, progress=False)
    a, b = _tree(tiny), _tree(again)
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    other = tmp_path / "c"
    generate(other, scenarios=1, frames=1, cavs=2, seed=12, beams=32, points_format="bin",
             split="test", progress=False)  # fmt: skip
    (o,) = (other / "test").iterdir()
    assert o.name != scen.name and list(o.rglob("*.bin")) and not list(o.rglob("*.pcd"))
    material = tmp_path / "d"
    generate(material, scenarios=1, frames=1, cavs=2, seed=11, beams=32, lidar="material",
             progress=False)  # fmt: skip
    (m,) = (material / "train").iterdir()
    proto_m = read_data_protocol(m)
    assert proto_m is not None
    lidar_m = proto_m["vehicle_base"]["sensing"]["perception"]["lidar"]
    assert lidar_m["sensor_model"] == "material" and "dropoff_intensity_limit" not in lidar_m
    assert lidar_m["channels"] == 32 and lidar_m["points_per_second"] == 32 * 1800 * 10
    # Same town and traffic, another sensor: other points.
    assert m.name == scen.name
    first = sorted((m / cavs[0]).glob("*.pcd"))[0].name
    assert (m / cavs[0] / first).read_bytes() != (scen / cavs[0] / first).read_bytes()


def test_read_back_equals_generated(tiny: Path) -> None:
    (scen,) = sorted((tiny / "train").iterdir())
    reader = Opv2vScenario(scen)
    from gevbev_core.data.synth.generate import scenario_seed

    sc = make_scenario(scenario_seed("train", 11, 0), frames=2, cavs=2, beams=32, name=scen.name)
    assert list(reader.cav_ids) == sc.cav_ids()
    for k, ts in enumerate(reader.frame_indices):
        want = render_frame(sc, k)
        got = reader.read_frame(ts)
        for w, g in zip(want, got.cavs, strict=True):
            assert w.cav_id == g.cav_id and w.frame_index == g.frame_index == ts
            np.testing.assert_allclose(g.points.xyz, w.points.xyz, atol=1e-5)
            np.testing.assert_allclose(
                g.points.intensity, w.points.intensity, atol=0.5 / 255 + 1e-6
            )
            np.testing.assert_allclose(g.lidar_pose, w.lidar_pose, atol=1e-6)
            np.testing.assert_allclose(g.noisy_ego_pose, w.noisy_ego_pose, atol=1e-6)
            assert g.ego_speed == pytest.approx(w.ego_speed, abs=1e-6)
            order = np.argsort(g.objects.ids)
            assert g.objects.ids[order].tolist() == sorted(w.objects.ids.tolist())
            wo = np.argsort(w.objects.ids)
            gd, wd = g.objects.data[order], w.objects.data[wo]
            np.testing.assert_allclose(gd[:, :6], wd[:, :6], atol=1e-5)
            dyaw = (gd[:, 6] - wd[:, 6] + np.pi) % (2 * np.pi) - np.pi
            np.testing.assert_allclose(dyaw, 0.0, atol=1e-6)
            assert g.road is not None and w.road is not None
            np.testing.assert_array_equal(g.road.mask, w.road.mask)
            assert g.vehicles is not None and w.vehicles is not None
            np.testing.assert_array_equal(g.vehicles.mask, w.vehicles.mask)
    hd = reader.hd_map()
    assert hd is not None and hd.mask.any() and hd.grid.resolution == pytest.approx(0.2)


def test_bad_arguments() -> None:
    with pytest.raises(ConfigError, match="beams"):
        make_scenario(1, frames=1, cavs=2, beams=16)
    with pytest.raises(ConfigError, match="cavs"):
        make_scenario(1, frames=1, cavs=9)
    with pytest.raises(ConfigError, match="lidar"):
        generate(Path("/nonexistent"), scenarios=1, frames=1, cavs=2, seed=0,
                 lidar="solid", progress=False)  # type: ignore[arg-type]  # fmt: skip
    with pytest.raises(ConfigError, match="format"):
        generate(Path("/nonexistent"), scenarios=1, frames=1, cavs=2, seed=0,
                 points_format="ply", progress=False)  # type: ignore[arg-type]  # fmt: skip

"""frame_sample: the frame -> training sample step, on a frame in memory or read from disk."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from gevbev_core.data.augment import GeometricConfig, augment_geometric
from gevbev_core.data.opv2v import Opv2vScenario, read_data_protocol
from gevbev_core.data.sample import build_sample, count_points_in_boxes
from gevbev_core.data.synth import make_scenario, render_frame
from gevbev_core.data.types import Boxes3D, CavFrame, ScenarioFrame
from gevbev_core.model.gevbev import ModelConfig
from gevbev_core.model.heads.targets import object_targets, road_targets
from gevbev_core.train.data import TrainSample, as_ego, frame_sample, list_items, load_item


def _objects_by_id(cav: CavFrame) -> CavFrame:
    o = np.argsort(cav.objects.ids)
    boxes = Boxes3D(cav.objects.data[o], cav.objects.frame_id, cav.objects.ids[o],
                    cav.objects.labels[o])  # fmt: skip
    speeds = None if cav.object_speeds is None else cav.object_speeds[o]
    return replace(cav, objects=boxes, object_speeds=speeds)


def test_frame_sample_in_memory_equals_load_item(scene: Path) -> None:
    proto = read_data_protocol(scene)
    assert proto is not None
    sc = make_scenario(int(proto["world"]["seed"]), frames=1, cavs=2, beams=32, name=scene.name)
    # The files list a CAV's objects by id, the renderer by vehicle index: same order here.
    cavs = tuple(_objects_by_id(c) for c in render_frame(sc, 0))
    frame = ScenarioFrame(scene.name, cavs[0].frame_index, cavs[0].stamp_ns, cavs)
    config = ModelConfig()
    for item in list_items(scene):
        got = frame_sample(frame, item.cav_id, config, np.random.default_rng(3), augment=True)
        want = load_item(item, config, np.random.default_rng(3), augment=True)
        assert got.sample.cav_ids == want.sample.cav_ids == (item.cav_id,)
        assert (got.sample.cav_index == 0).all() and got.sample.is_free_space.any()
        np.testing.assert_allclose(got.sample.points, want.sample.points, atol=1e-4)
        np.testing.assert_allclose(got.sample.intensity, want.sample.intensity, atol=1e-6)
        np.testing.assert_array_equal(got.sample.boxes.ids, want.sample.boxes.ids)
        np.testing.assert_allclose(got.sample.boxes.data, want.sample.boxes.data, atol=1e-4)
        np.testing.assert_array_equal(got.sample.box_num_points, want.sample.box_num_points)
        for a, b in ((got.road, want.road), (got.object, want.object)):
            assert len(a) > 0
            np.testing.assert_array_equal(a.labels, b.labels)
            np.testing.assert_allclose(a.xy, b.xy, atol=1e-3)


def _by_definition(
    frame: ScenarioFrame, cav_id: str, config: ModelConfig, seed: int
) -> TrainSample:
    """frame_sample the slow way: the sample of ALL CAVs, then the ego's points only."""
    rng = np.random.default_rng(seed)
    full = build_sample(as_ego(frame, cav_id), free_space=config.free_space)
    own = full.cav_index == 0
    real = full.points[own & (full.intensity >= 0)]
    sample = replace(
        full,
        cav_ids=full.cav_ids[:1],
        t_ego_from_cav=full.t_ego_from_cav[:1],
        points=full.points[own],
        intensity=full.intensity[own],
        cav_index=full.cav_index[own],
        box_num_points=count_points_in_boxes(real, full.boxes.data),
    )
    sample, _ = augment_geometric(sample, rng, GeometricConfig())
    return TrainSample(sample, road_targets(sample, rng), object_targets(sample, rng))


def test_frame_sample_is_the_ego_part_of_the_all_cav_sample(scene: Path) -> None:
    item = list_items(scene)[0]
    frame = Opv2vScenario(scene).read_frame(item.frame_index)
    config = ModelConfig()
    for cav in frame.cavs:
        got = frame_sample(frame, cav.cav_id, config, np.random.default_rng(9), augment=True)
        want = _by_definition(frame, cav.cav_id, config, 9)
        assert got.sample.cav_ids == want.sample.cav_ids
        for name in ("points", "intensity", "cav_index", "t_ego_from_cav", "box_num_points"):
            np.testing.assert_array_equal(getattr(got.sample, name), getattr(want.sample, name))
        np.testing.assert_array_equal(got.sample.boxes.data, want.sample.boxes.data)
        assert len(got.sample.boxes) > 0 and got.sample.is_free_space.any()
        for a, b in ((got.road, want.road), (got.object, want.object)):
            np.testing.assert_array_equal(a.xy, b.xy)
            np.testing.assert_array_equal(a.labels, b.labels)

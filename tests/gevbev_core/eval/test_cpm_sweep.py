"""The CPM-size sweep on a tiny synthetic frame: request sizes, bytes, IoUs against references."""

from __future__ import annotations

import dataclasses
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from gevbev_core.boxes.ego import ego_box, ego_cells
from gevbev_core.cpm import (
    CpmRequestData,
    GridEvidence,
    Strategy,
    encode_compact,
    fuse,
    make_request,
    make_response,
    response_bytes,
    road_cells_in_frame,
)
from gevbev_core.cpm.select import planar
from gevbev_core.data.opv2v import Opv2vScenario
from gevbev_core.data.sample import build_sample
from gevbev_core.data.synth import generate
from gevbev_core.data.types import BevRaster, ScenarioFrame
from gevbev_core.errors import ConfigError, DataFormatError
from gevbev_core.eval import KindMeters, draw_cav, eval_grid, frame_maps, object_gt, road_gt
from gevbev_core.eval.cpm_sweep import (
    RECORD_KEYS,
    CellLookup,
    CpmSweepMeter,
    cpm_sweep,
    plot_cpm_sweep,
)
from gevbev_core.eval.grids import sample_raster
from gevbev_core.evidential import EvidenceField
from gevbev_core.metrics.bev import BevIouMeter, positive_prediction
from gevbev_core.model.gevbev import GevBEV, Prediction
from gevbev_core.model.heads.det import Detections
from gevbev_core.model.heads.dist_fields import SoftmaxField

GRID = eval_grid(0.4)
CELLS = GRID.cell_centers()
#: Graded ego: centres on the cells with x < EGO_X, u ramping with y from 0.05 to 0.95.
EGO_X = 10.0
#: Perfect coop: centres on the cells with x >= COOP_X, evidence 500 on the GT class.
COOP_X = -20.0
THRESHOLDS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


@pytest.fixture(scope="module")
def scenario(tmp_path_factory: pytest.TempPathFactory) -> Opv2vScenario:
    root = tmp_path_factory.mktemp("cpm_synth")
    generate(
        root, scenarios=1, frames=1, cavs=2, seed=3, beams=32, split="test",
        points_format="bin", progress=False,
    )  # fmt: skip
    return Opv2vScenario(next(p for p in sorted((root / "test").iterdir()) if p.is_dir()))


@pytest.fixture(scope="module")
def frame1(scenario: Opv2vScenario) -> ScenarioFrame:
    return scenario.read_frame(scenario.frame_indices[0])


@pytest.fixture(scope="module")
def hd_map(scenario: Opv2vScenario) -> BevRaster:
    m = scenario.hd_map()
    assert m is not None
    return m


def _no_boxes() -> Detections:
    z = np.zeros(0)
    return Detections(np.zeros((0, 7)), z, z.copy(), z.copy())


def _field(xy_ego: np.ndarray, ev: np.ndarray, t_cav_from_ego: np.ndarray, fid: str):
    """Centres where the ego points xy_ego land in the CAV's frame (planar move, as the CPM
    queries move), sigmas 0.02 m: drawn at those points the field gives `ev` (the neighbours
    0.4 m away add exp(-200) = 0 in float32)."""
    rot, shift = planar(t_cav_from_ego)
    centres = (xy_ego @ rot.T + shift).astype(np.float32)
    return EvidenceField(centres, ev.astype(np.float32), np.full((len(ev), 4), 0.02), fid)


def _gt(frame: ScenarioFrame) -> dict[str, np.ndarray]:
    truth = build_sample(frame)
    return {"road": road_gt(frame.ego.road, GRID)[0], "object": object_gt(truth.boxes.data, GRID)}


def _ego_u() -> np.ndarray:
    """float64[H*W]: the designed ego uncertainty of each cell (meaningful where x < EGO_X)."""
    return 0.05 + 0.9 * (CELLS[:, 1] + 50.0) / 100.0


def graded_predictions(frame: ScenarioFrame) -> list[Prediction]:
    """Ego: the GT class of the cells with x < EGO_X with evidence E = 2 / u - 2 (u from
    _ego_u); coop: the GT class of the cells with x >= COOP_X with evidence 500."""
    gt = _gt(frame)
    truth = build_sample(frame)
    out = []
    for k, cav in enumerate(frame.cavs):
        fid = cav.points.frame_id
        t_cav_from_ego = np.linalg.inv(truth.t_ego_from_cav[k])
        mine = CELLS[:, 0] < EGO_X if k == 0 else CELLS[:, 0] >= COOP_X
        e = 2.0 / _ego_u() - 2.0 if k == 0 else np.full(len(CELLS), 500.0)
        fields = []
        for name in ("road", "object"):
            ev = np.where(gt[name][mine, None], [1.0, 0.0], [0.0, 1.0]) * e[mine, None]
            fields.append(_field(CELLS[mine], ev, t_cav_from_ego, fid))
        out.append(Prediction(fid, fields[0], fields[1], _no_boxes()))
    return out


def random_predictions(frame: ScenarioFrame, seed: int = 0) -> list[Prediction]:
    """Per CAV 2000 random centres within 30 m of its sensor, gamma evidence, sigmas 0.2..1 m."""
    rng = np.random.default_rng(seed)
    out = []
    for cav in frame.cavs:
        fields = []
        for _ in ("road", "object"):
            n = 2000
            c = rng.uniform(-30, 30, (n, 2)).astype(np.float32)
            ev = rng.gamma(0.5, 2.0, (n, 2)).astype(np.float32)
            sig = rng.uniform(0.2, 1.0, (n, 4)).astype(np.float32)
            fields.append(EvidenceField(c, ev, sig, cav.points.frame_id))
        out.append(Prediction(cav.points.frame_id, fields[0], fields[1], _no_boxes()))
    return out


def _rows(records: list[dict[str, Any]], layer: str, strategy: str) -> list[dict[str, Any]]:
    rows = [r for r in records if r["layer"] == layer and r["strategy"] == strategy]
    return sorted(rows, key=lambda r: r["u_ego"])


@pytest.fixture(scope="module")
def graded(frame1: ScenarioFrame, hd_map: BevRaster) -> list[dict[str, Any]]:
    meter = CpmSweepMeter(THRESHOLDS)
    meter.add(frame1, graded_predictions(frame1), hd_map)
    return meter.records()


def test_records_keys_and_count(graded: list[dict[str, Any]]):
    assert len(graded) == 2 * 2 * len(THRESHOLDS)
    assert all(tuple(r) == RECORD_KEYS for r in graded)
    assert {(r["layer"], r["strategy"]) for r in graded} == {
        (layer, s) for layer in ("road", "object") for s in ("all", "road")
    }
    assert all(r["frames"] == 1 for r in graded)
    for r in graded:  # CPM_road's map is labelled; share-all on that map is its baseline
        road = r["strategy"] == "road"
        assert r["hd_map"] == ("ground_truth_raster" if road else None)
        assert (r["iou_all_share_all_on_map"] is not None) == road
        assert (r["bytes_share_all_on_map"] is not None) == road
    assert [r["u_ego"] for r in _rows(graded, "road", "all")] == list(THRESHOLDS)


def test_requested_and_answered_cells_are_the_designed_ones(
    graded: list[dict[str, Any]], frame1: ScenarioFrame, hd_map: BevRaster
):
    # Ego cells x < EGO_X carry u = _ego_u(); the rest is unobserved or has no evidence
    # (u = 1): always requested. The coop answers where its centres are (x >= COOP_X).
    cared = road_cells_in_frame(hd_map, GRID, frame1.ego.lidar_pose)
    for layer in ("road", "object"):
        for strategy, area in (("all", np.ones(GRID.num_cells, bool)), ("road", cared)):
            for r in _rows(graded, layer, strategy):
                req = area & ((CELLS[:, 0] >= EGO_X) | (_ego_u() >= r["u_ego"]))
                answered = req & (CELLS[:, 0] >= COOP_X)
                assert r["requested_cells"] == req.sum()
                assert r["answered_cells"] == answered.sum()
                assert r["bytes_paper"] == 8 * answered.sum()
                assert r["bytes_float32"] == 8 + 12 * answered.sum()


def test_bytes_fall_with_the_threshold_and_road_is_smaller(graded: list[dict[str, Any]]):
    for layer in ("road", "object"):
        rows_all, rows_road = _rows(graded, layer, "all"), _rows(graded, layer, "road")
        for key in ("bytes_paper", "bytes_float32", "requested_cells", "answered_cells"):
            v = [r[key] for r in rows_all]
            assert all(a >= b for a, b in pairwise(v)), (layer, key, v)
            assert v[0] > v[-1]  # the ramp spans the thresholds: the request does shrink
            for a, b in zip(rows_all, rows_road, strict=True):
                assert b[key] <= a[key]
            assert rows_road[0][key] < rows_all[0][key]
        for r in rows_all + rows_road:
            assert r["bytes_compact"] < r["bytes_float32"]
            assert r["bytes_paper"] <= r["bytes_share_all"]


def test_the_perfect_coop_fills_in_every_requested_cell(graded: list[dict[str, Any]]):
    # Ego and coop are right wherever they have evidence and the coop covers whatever the
    # ego requests: every CPM_all map is the GT; COMPACT quantisation cannot flip (500, 0).
    for layer in ("road", "object"):
        for r in _rows(graded, layer, "all"):
            assert r["iou_all"] == pytest.approx(100.0)
            assert r["iou_all_compact"] == pytest.approx(100.0)
            assert r["iou_all_share_all"] == pytest.approx(100.0)


def test_zero_threshold_requests_everything_and_equals_share_all(
    frame1: ScenarioFrame, hd_map: BevRaster
):
    preds = random_predictions(frame1)
    meter = CpmSweepMeter((0.0, 0.5))
    meter.add(frame1, preds, hd_map)
    cared = road_cells_in_frame(hd_map, GRID, frame1.ego.lidar_pose)
    for layer in ("road", "object"):
        r_all, r_all_half = _rows(meter.records(), layer, "all")
        r_road = _rows(meter.records(), layer, "road")[0]
        assert r_all["requested_cells"] == GRID.num_cells
        assert r_road["requested_cells"] == cared.sum()
        assert r_all_half["requested_cells"] < GRID.num_cells
        assert r_all["bytes_paper"] == r_all["bytes_share_all"]
        assert r_all["bytes_compact"] == r_all["bytes_share_all_compact"]
        assert r_all["iou_all"] == r_all["iou_all_share_all"]
        assert r_all["iou_obs"] == r_all["iou_obs_share_all"]
        # CPM_road at u_ego = 0 asks every map cell: it is share-all on the map.
        assert r_road["iou_all"] == r_road["iou_all_share_all_on_map"]
        assert r_road["bytes_paper"] == r_road["bytes_share_all_on_map"]
        assert r_road["bytes_paper"] < r_all["bytes_share_all"]


def test_share_all_against_an_independent_count(frame1: ScenarioFrame, hd_map: BevRaster):
    # The coop's field drawn at every ego cell by the evaluation's own draw (float64 path),
    # answered wherever it has evidence; IoU_all against the evaluation's fused map.
    preds = random_predictions(frame1, seed=1)
    meter = CpmSweepMeter((0.5,))
    meter.add(frame1, preds, hd_map)
    truth = build_sample(frame1)
    maps = frame_maps(frame1, preds)
    ref = KindMeters()
    ref.add(maps.fused, maps)
    full = np.ones(GRID.num_cells, bool)
    for layer in ("road", "object"):
        d = draw_cav(getattr(preds[1], layer), CELLS, np.linalg.inv(truth.t_ego_from_cav[1]))
        ok = d.observed & (d.values.astype(np.float64).sum(axis=1) > 0)
        cells = np.flatnonzero(ok).astype(np.uint32)
        r = _rows(meter.records(), layer, "all")[0]
        assert r["bytes_share_all"] == 8 * len(cells)
        compact = len(encode_compact(full, cells, d.values[ok]))
        assert r["bytes_share_all_compact"] == compact
        assert r["iou_all_share_all"] == pytest.approx(ref.result()[layer]["iou_all"], abs=1e-9)


def _slow_record(
    frame: ScenarioFrame,
    preds: list[Prediction],
    hd_map: BevRaster,
    strategy: str,
    thr: float,
) -> dict[str, dict[str, float]]:
    """One (strategy, threshold) the long way: the ego's fields drawn on the grid, make_request,
    make_response from the coop's own fields, fuse, BevIouMeter."""
    ego = frame.ego
    t_map_from_ego = ego.lidar_pose
    ev = {n: GridEvidence.from_source(getattr(preds[0], n), GRID) for n in ("road", "object")}
    cared = None if strategy == "all" else road_cells_in_frame(hd_map, GRID, t_map_from_ego)
    masks = {n: make_request(ev[n].uncertainty(), cared, thr) for n in ev}
    req = CpmRequestData(
        ego.cav_id, 7, frame.stamp_ns, t_map_from_ego, GRID, thr,
        Strategy.ALL if strategy == "all" else Strategy.ROAD, masks["road"], masks["object"],
    )  # fmt: skip
    responses = []
    for cav, p in zip(frame.cavs[1:], preds[1:], strict=True):
        assert isinstance(p.road, EvidenceField) and isinstance(p.object, EvidenceField)
        responses.append(
            make_response(req, p.road, p.object, cav.lidar_pose, sender_id=cav.cav_id, stamp_ns=0)
        )
    fused = fuse(req, ev["road"], ev["object"], responses)
    gt = _gt(frame)
    # objects: all cells but the ego's footprint (boxes.ego)
    valid = {"road": road_gt(ego.road, GRID)[1], "object": ~ego_cells(CELLS, ego_box(frame))}
    out = {}
    for n in ("road", "object"):
        layer = fused.road if n == "road" else fused.object
        meter = BevIouMeter()
        v = valid[n]
        meter.add((positive_prediction(layer.p) & layer.observed)[v], gt[n][v], layer.observed[v])
        res = meter.result()
        sizes = [response_bytes(req, r)[n] for r in responses]
        out[n] = {
            "iou_all": 100 * res.iou_all,
            "iou_obs": 100 * res.iou_obs,
            "bytes_paper": sum(s.paper for s in sizes),
            "bytes_float32": sum(s.float32 for s in sizes),
            "bytes_compact": sum(s.compact for s in sizes),
            "requested_cells": int(masks[n].sum()),
        }
    return out


def test_against_the_slow_pipeline(frame1: ScenarioFrame, hd_map: BevRaster):
    preds = random_predictions(frame1, seed=2)
    meter = CpmSweepMeter((0.3, 0.8))
    meter.add(frame1, preds, hd_map)
    for strategy, thr in (("all", 0.3), ("road", 0.8)):
        slow = _slow_record(frame1, preds, hd_map, strategy, thr)
        for layer in ("road", "object"):
            r = next(
                r
                for r in meter.records()
                if (r["layer"], r["strategy"], r["u_ego"]) == (layer, strategy, thr)
            )
            for key, want in slow[layer].items():
                assert r[key] == pytest.approx(want, abs=1e-9), (strategy, layer, key)


def test_cell_lookup_answers_like_the_field():
    rng = np.random.default_rng(5)
    field = EvidenceField(
        rng.uniform(-40, 40, (3000, 2)),
        rng.gamma(0.5, 2.0, (3000, 2)),
        rng.uniform(0.2, 1.0, (3000, 4)),
        "coop/lidar",
    )
    yaw = np.deg2rad(33.0)
    t_map_from_coop = np.eye(4)
    t_map_from_coop[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    t_map_from_coop[:3, 3] = [7.3, -4.1, 0.2]
    t_map_from_ego = np.eye(4)
    t_map_from_ego[:3, 3] = [-3.0, 2.0, 0.0]
    look = CellLookup.from_field(field, GRID, np.linalg.inv(t_map_from_coop) @ t_map_from_ego)
    mask = rng.random(GRID.num_cells) < 0.3
    req = CpmRequestData("ego", 1, 0, t_map_from_ego, GRID, 0.5, Strategy.ALL, mask, ~mask)
    fast = make_response(req, look, look, t_map_from_coop, sender_id="c", stamp_ns=0)
    slow = make_response(req, field, field, t_map_from_coop, sender_id="c", stamp_ns=0)
    for name in ("road", "object"):
        assert len(slow.layer(name)) > 1000
        np.testing.assert_array_equal(fast.layer(name).cells, slow.layer(name).cells)
        np.testing.assert_allclose(
            fast.layer(name).evidence, slow.layer(name).evidence, rtol=1e-5, atol=1e-7
        )
    with pytest.raises(ValueError, match="cell centres"):
        look.draw(np.array([[0.1, 0.1]], np.float32))
    assert look.draw(np.zeros((0, 2), np.float32)).shape == (0, 2)


def test_without_hd_map_the_ego_road_raster_is_the_cared_area(frame1: ScenarioFrame):
    preds = random_predictions(frame1, seed=3)
    meter = CpmSweepMeter((0.0,))
    meter.add(frame1, preds, None)
    assert frame1.ego.road is not None
    road = sample_raster(frame1.ego.road, CELLS)[0]
    for layer in ("road", "object"):
        assert _rows(meter.records(), layer, "road")[0]["requested_cells"] == road.sum()
    bare = dataclasses.replace(
        frame1, cavs=(dataclasses.replace(frame1.ego, road=None), *frame1.cavs[1:])
    )
    with pytest.raises(DataFormatError, match="HD map"):
        CpmSweepMeter((0.5,)).add(bare, preds, None)


def test_bad_configuration_and_softmax_fields(frame1: ScenarioFrame, hd_map: BevRaster):
    with pytest.raises(ConfigError, match="thresholds"):
        CpmSweepMeter((0.5, 1.5))
    with pytest.raises(ConfigError, match="u_coop"):
        CpmSweepMeter(u_coop=0.0)
    preds = random_predictions(frame1)
    soft = SoftmaxField(np.zeros((1, 2), np.float32), np.full((1, 2), 0.5, np.float32), "x")
    bad = [dataclasses.replace(preds[0], road=soft), *preds[1:]]
    with pytest.raises(ConfigError, match="evidence field"):
        CpmSweepMeter().add(frame1, bad, hd_map)


def test_cpm_sweep_runs_the_model_once_per_frame_and_plots(
    scenario: Opv2vScenario, model: GevBEV, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    calls = []
    predict = model.predict

    def counting(points: Any, frame_ids: Any) -> list[Prediction]:
        calls.append(list(frame_ids))
        return predict(points, frame_ids)

    monkeypatch.setattr(model, "predict", counting)
    records = cpm_sweep(scenario.path, model, thresholds=(0.2, 0.7), progress=False)
    assert len(calls) == 1 and len(calls[0]) == 2  # one batched call for both CAVs
    assert len(records) == 2 * 2 * 2 and all(tuple(r) == RECORD_KEYS for r in records)
    assert all(r["frames"] == 1 and r["bytes_share_all"] > 0 for r in records)
    png = plot_cpm_sweep(records, tmp_path / "fig" / "cpm_size.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(png) as im:
        assert im.size[0] > 600 and im.size[1] > 400

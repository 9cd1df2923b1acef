"""CPM-size sweep: bytes and IoU of uncertainty-selected CPMs against u_ego (paper's figure)."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gevbev_core.cooperative import (
    EgoView,
    FrameEvidence,
    RequestMode,
    RequestPlanner,
    Responder,
)
from gevbev_core.cpm.accounting import LayerBytes, response_bytes
from gevbev_core.cpm.encoding import compact_roundtrip
from gevbev_core.cpm.fusion import FusionResult, GridEvidence, fuse
from gevbev_core.cpm.keypoint_encoding import encode_keypoints
from gevbev_core.cpm.select import (
    CpmRequestData,
    CpmResponseData,
    LayerEvidence,
    Strategy,
    draw_observed,
    planar,
    road_cells_in_frame,
)
from gevbev_core.data.sample import CropRange, build_sample
from gevbev_core.data.types import BevRaster, GridSpec, ScenarioFrame
from gevbev_core.errors import ConfigError, DataFormatError
from gevbev_core.eval.frame import LAYERS, frame_context
from gevbev_core.eval.grids import object_gt, sample_raster
from gevbev_core.eval.run import frame_list, iter_frames, predict_frame
from gevbev_core.evidential.field import EvidenceField
from gevbev_core.metrics.bev import BevIouMeter, positive_prediction
from gevbev_core.model.gevbev import GevBEV, Prediction
from gevbev_core.model.heads.keypoints import stage_two_bytes

__all__ = [
    "CPM_THRESHOLDS",
    "HD_MAP_SOURCE",
    "RECORD_KEYS",
    "STRATEGIES",
    "CellLookup",
    "CpmSweepMeter",
    "cpm_sweep",
    "plot_cpm_sweep",
]

B = NDArray[np.bool_]
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

#: The paper's u_ego thresholds of the CPM-size figure.
CPM_THRESHOLDS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
#: Cared areas: "all" = the whole ego grid (CPM_all), "road" = HD-map road cells (CPM_road).
STRATEGIES = {"all": Strategy.ALL, "road": Strategy.ROAD}
_MODES = {"all": RequestMode.CPM_ALL, "road": RequestMode.CPM_ROAD}
#: Keys of every record of cpm_sweep / CpmSweepMeter.records, in this order.
RECORD_KEYS = (
    "layer",
    "strategy",
    "u_ego",
    "bytes_paper",
    "bytes_float32",
    "bytes_compact",
    "bytes_share_all",
    "bytes_share_all_compact",
    "iou_all",
    "iou_obs",
    "iou_all_share_all",
    "iou_obs_share_all",
    "iou_all_compact",
    "hd_map",
    "iou_all_share_all_on_map",
    "bytes_share_all_on_map",
    "requested_cells",
    "answered_cells",
    "bytes_stage_two",
    "bytes_stage_two_compact",
    "frames",
)
#: What CPM_road's HD map is: in the synthetic world hd_map.png is the town's road raster, the
#: very raster the road GT comes from (and without hd_map.png the ego's road GT stands in), so
#: CPM_road's cared area is an oracle. Each record says so ("hd_map"); the fair baseline is
#: share-all restricted to the same map cells (iou_all_share_all_on_map).
HD_MAP_SOURCE = "ground_truth_raster"
#: A query of a CellLookup must lie this close (m) to a cell centre of its grid.
_CENTRE_TOL = 1e-3


@dataclass(frozen=True)
class CellLookup:
    """A cooperative CAV's layer field drawn once at every cell centre of the ego grid.

    An EvidenceSource (draw / observed / draw_observed) for queries that are those cell
    centres moved into the coop's frame (as answer_layer moves them): each query is moved
    back into the ego frame and answered with the value drawn at its cell, so make_response
    gets the field's values at the requested cells without drawing it again per request.
    grid: the ego grid; rot float64[2, 2], shift float64[2]: planar(t_coop_from_ego);
    cell_evidence float32[H*W, 2], cell_observed bool[H*W]: the field at the moved centres.
    """

    grid: GridSpec
    rot: F64
    shift: F64
    cell_evidence: F32
    cell_observed: B

    @staticmethod
    def from_field(field: EvidenceField, grid: GridSpec, t_coop_from_ego: F64) -> CellLookup:
        """Draw `field` (coop frame) at every cell centre of `grid` (ego frame), moved into
        the coop's frame with t_coop_from_ego (float64[4, 4]) exactly as answer_layer does."""
        rot, shift = planar(t_coop_from_ego)
        q = (grid.cell_centers() @ rot.T + shift).astype(np.float32)
        ev, obs = draw_observed(field, q)
        return CellLookup(grid, rot, shift, ev, obs)

    def _cells(self, query_xy: NDArray[np.floating]) -> NDArray[np.int64]:
        q = np.asarray(query_xy, np.float64).reshape(-1, 2)
        xy = (q - self.shift) @ self.rot  # inverse of x @ rot.T + shift (rot orthonormal)
        idx, inside = self.grid.cell_of(xy)
        off = np.abs(xy - self.grid.cell_centers()[np.where(inside, idx, 0)])
        if not np.all(inside) or np.any(off > _CENTRE_TOL):
            raise ValueError(
                "CellLookup: queries must be the grid's cell centres moved into the coop "
                "frame (draw the field itself at other points)"
            )
        return idx

    def draw_observed(self, query_xy: NDArray[np.floating]) -> tuple[F32, B]:
        """Evidence float32[M, 2] and observed bool[M] at the queried cell centres."""
        idx = self._cells(query_xy)
        return self.cell_evidence[idx], self.cell_observed[idx]

    def draw(self, query_xy: NDArray[np.floating]) -> F32:
        """Evidence float32[M, 2] at the queried cell centres."""
        return self.draw_observed(query_xy)[0]

    def observed(self, query_xy: NDArray[np.floating]) -> B:
        """Observed bool[M] at the queried cell centres."""
        return self.draw_observed(query_xy)[1]


def _pct(x: float) -> float | None:
    return None if not math.isfinite(x) else 100.0 * float(x)


@dataclass
class _Acc:
    """Sums over frames of one (layer, strategy, threshold) or of one layer's share-all."""

    bytes: LayerBytes = field(default_factory=lambda: LayerBytes(0, 0, 0, 0))
    requested: int = 0
    iou: BevIouMeter = field(default_factory=BevIouMeter)
    iou_compact: BevIouMeter = field(default_factory=BevIouMeter)


class CpmSweepMeter:
    """CPM bytes and fused-map IoUs of uncertainty-selected requests, pooled over frames.

    Per frame (add), with the nodes' components (gevbev_core.cooperative): the ego's
    RequestPlanner asks per layer for the cells with u_ego >= u_thr, u_ego from its own field
    on the evaluation grid (1.0 where unobserved), within the whole grid (strategy "all",
    CPM_all) or the road cells of the map (strategy "road", CPM_road); every cooperative
    CAV's Responder answers (u_coop); the ego fuses its own evidence with the answers
    (fuse). Bytes are those of the answers, summed over the cooperative CAVs
    (response_bytes: paper 8 B / cell, FLOAT32, COMPACT). The share-all baseline answers
    the share-all request. Share-all on the map (the baseline of CPM_road): every CAV answers
    every road cell of the map (the CPM_road request at u_ego = 0), so it has the same oracle
    map as CPM_road (HD_MAP_SOURCE). IoUs pool over frames as the evaluation does (road on the
    cells with road GT, objects on all cells but the ego's footprint); iou_all_compact fuses
    the answers after the COMPACT quantisation (compact_roundtrip).
    """

    def __init__(
        self,
        thresholds: Sequence[float] = CPM_THRESHOLDS,
        *,
        res: float = 0.4,
        u_coop: float = 1.0,
    ) -> None:
        ts = tuple(float(t) for t in thresholds)
        if not ts or any(not 0.0 <= t <= 1.0 for t in ts):
            raise ConfigError(f"cpm sweep: thresholds must be in [0, 1], at least one: {ts}")
        if not 0.0 < u_coop <= 1.0:
            raise ConfigError(f"cpm sweep: u_coop must be in (0, 1], got {u_coop}")
        if res <= 0:
            raise ConfigError(f"cpm sweep: res must be > 0, got {res}")
        self.thresholds = ts
        self.res = float(res)
        self.u_coop = float(u_coop)
        self.frames = 0
        self.seconds = 0.0
        self._acc = {(layer, s, t): _Acc() for layer in LAYERS for s in STRATEGIES for t in ts}
        self._share = {layer: _Acc() for layer in LAYERS}
        self._share_map = {layer: _Acc() for layer in LAYERS}
        self._planner: RequestPlanner | None = None
        # bytes of the cooperative CAVs' proposals + keypoints (float32, COMPACT keypoints)
        self.stage_two = self.stage_two_compact = 0

    def add(
        self, frame: ScenarioFrame, predictions: Sequence[Prediction], hd_map: BevRaster | None
    ) -> None:
        """One frame from one Prediction per CAV (frame.cavs order, each in its own frame).

        hd_map: the town's road raster in "map" (Opv2vScenario.hd_map()); None (OPV2V has no
        HD map) makes the ego's own road raster stand in for it (DataFormatError if the frame
        has neither).
        """
        start = time.perf_counter()
        for p in predictions:
            for name in LAYERS:
                if not isinstance(getattr(p, name), EvidenceField):
                    raise ConfigError(
                        f"cpm sweep: the {name} field of {p.frame_id} is not an evidence field "
                        "(the bev variant has no evidence to share): use gevbev or evibev"
                    )
        ctx = frame_context(frame, predictions, self.res, CropRange())
        grid = ctx.grid
        truth = build_sample(frame, crop=ctx.crop)
        gt = {"road": ctx.road_gt, "object": object_gt(truth.boxes.data, grid)}
        # Objects: every cell but the ego's footprint (boxes.ego), as the evaluation scores them.
        valid = {"road": ctx.road_valid, "object": ~ctx.ego_cells}
        # The ego's own evidence: the draws of frame_context are GridEvidence.from_source's.
        ego_ev = {
            name: GridEvidence(
                np.where(d.observed[:, None], d.values, np.float32(0)).astype(np.float32),
                d.observed.copy(),
            )
            for name, d in ctx.ego_draws.items()
        }
        ego = frame.ego
        t_map_from_ego = np.asarray(ego.lidar_pose, np.float64)
        road_cells = self._road_cells(frame, hd_map, grid, t_map_from_ego)
        view = EgoView(
            frame.stamp_ns, t_map_from_ego, grid, ego_ev["road"], ego_ev["object"], road_cells
        )
        if self._planner is None or self._planner.ego_id != ego.cav_id:
            self._planner = RequestPlanner(ego.cav_id, deadline_ns=None)
        planner = self._planner
        coops = []
        for cav, pred in zip(frame.cavs[1:], predictions[1:], strict=True):
            t_coop_from_ego = np.linalg.inv(cav.lidar_pose) @ t_map_from_ego
            looks = {
                name: CellLookup.from_field(getattr(pred, name), grid, t_coop_from_ego)
                for name in LAYERS
            }
            evidence = FrameEvidence(cav.stamp_ns, cav.lidar_pose, looks["road"], looks["object"])
            coops.append((Responder(cav.cav_id, u_coop=self.u_coop), evidence))

        def answer(request: CpmRequestData | None) -> tuple[CpmRequestData, list[CpmResponseData]]:
            if request is None:
                raise DataFormatError(f"{frame.scenario}/{frame.frame_index}: no request made")
            answers = [responder.answer(request, evidence) for responder, evidence in coops]
            return request, [a for a in answers if a is not None]

        def tally(
            acc: dict[str, _Acc], request: CpmRequestData, responses: list[CpmResponseData]
        ) -> None:
            fused = fuse(request, ego_ev["road"], ego_ev["object"], responses)
            quantised = fuse(
                request,
                ego_ev["road"],
                ego_ev["object"],
                [_quantised(request, r) for r in responses],
            )
            sizes = [response_bytes(request, r) for r in responses]
            for name in LAYERS:
                a = acc[name]
                a.requested += int(request.mask(name).sum())
                for size in sizes:
                    a.bytes = a.bytes + size[name]
                _add_iou(a.iou, fused, name, gt[name], valid[name])
                _add_iou(a.iou_compact, quantised, name, gt[name], valid[name])

        for s in STRATEGIES:
            for t in self.thresholds:
                acc = {name: self._acc[(name, s, t)] for name in LAYERS}
                tally(acc, *answer(planner.plan(view, _MODES[s], u_ego=t)))
        tally(self._share, *answer(planner.plan(view, RequestMode.SHARE_ALL)))
        on_map = planner.plan(view, RequestMode.CPM_ROAD, u_ego=0.0)  # every map road cell
        tally(self._share_map, *answer(on_map))
        for p in predictions[1:]:
            if p.keypoints is not None:
                kp, n = p.keypoints, len(p.detections)
                self.stage_two += stage_two_bytes(n, float32_keypoints=(len(kp), kp.channels))
                packed = len(encode_keypoints(kp))
                self.stage_two_compact += stage_two_bytes(n, packed_keypoints=packed)
        self.frames += 1
        self.seconds += time.perf_counter() - start

    def _road_cells(
        self, frame: ScenarioFrame, hd_map: BevRaster | None, grid: GridSpec, t_map_from_ego: F64
    ) -> B:
        if hd_map is not None:
            return road_cells_in_frame(hd_map, grid, t_map_from_ego)
        if frame.ego.road is None:
            raise DataFormatError(
                f"{frame.scenario}/{frame.frame_index}: CPM_road needs the scenario's HD map "
                "(hd_map.yaml) or the ego's road raster (<frame>_bev.png); neither is there"
            )
        return sample_raster(frame.ego.road, grid.cell_centers())[0]

    def records(self) -> list[dict[str, Any]]:
        """One dict per (layer, strategy, threshold), keys RECORD_KEYS: bytes and cells are
        means per frame (summed over the cooperative CAVs), IoUs pooled over frames in %
        (None when undefined), share-all figures repeated on every record of the layer; records
        of strategy "road" carry hd_map (HD_MAP_SOURCE) and the share-all-on-map figures
        (None on strategy "all", which uses no map)."""
        n = max(self.frames, 1)
        out = []
        for layer in LAYERS:
            sh = self._share[layer]
            shr = sh.iou.result()
            sm = self._share_map[layer]
            smr = sm.iou.result()
            for s in STRATEGIES:
                road = s == "road"
                for t in self.thresholds:
                    a = self._acc[(layer, s, t)]
                    r, rc = a.iou.result(), a.iou_compact.result()
                    rec = {
                        "layer": layer,
                        "strategy": s,
                        "u_ego": t,
                        "bytes_paper": a.bytes.paper / n,
                        "bytes_float32": a.bytes.float32 / n,
                        "bytes_compact": a.bytes.compact / n,
                        "bytes_share_all": sh.bytes.paper / n,
                        "bytes_share_all_compact": sh.bytes.compact / n,
                        "iou_all": _pct(r.iou_all),
                        "iou_obs": _pct(r.iou_obs),
                        "iou_all_share_all": _pct(shr.iou_all),
                        "iou_obs_share_all": _pct(shr.iou_obs),
                        "iou_all_compact": _pct(rc.iou_all),
                        "hd_map": HD_MAP_SOURCE if road else None,
                        "iou_all_share_all_on_map": _pct(smr.iou_all) if road else None,
                        "bytes_share_all_on_map": sm.bytes.paper / n if road else None,
                        "requested_cells": a.requested / n,
                        "answered_cells": a.bytes.num_cells / n,
                        "bytes_stage_two": self.stage_two / n,
                        "bytes_stage_two_compact": self.stage_two_compact / n,
                        "frames": self.frames,
                    }
                    out.append({k: rec[k] for k in RECORD_KEYS})
        return out


def _quantised(request: CpmRequestData, response: CpmResponseData) -> CpmResponseData:
    """The response as the ego decodes it from COMPACT (evidence log-quantised)."""

    def q(name: str) -> LayerEvidence:
        layer = response.layer(name)
        if len(layer) == 0:
            return layer
        ev = compact_roundtrip(request.mask(name), layer.cells, layer.evidence)
        return LayerEvidence(layer.cells, ev)

    return dataclasses.replace(response, road=q("road"), object=q("object"))


def _add_iou(meter: BevIouMeter, fused: FusionResult, name: str, gt: B, valid: B) -> None:
    if not valid.any():
        return  # no GT for this layer (no road raster): no vote, as in the evaluation
    layer = fused.road if name == "road" else fused.object
    pos = positive_prediction(layer.p) & layer.observed
    meter.add(pos[valid], gt[valid], layer.observed[valid])


def cpm_sweep(
    data: Path,
    model: GevBEV,
    *,
    thresholds: Sequence[float] = CPM_THRESHOLDS,
    res: float = 0.4,
    max_frames: int | None = None,
    every: int = 1,
    u_coop: float = 1.0,
    progress: bool = True,
    threads: int | None = 1,
) -> list[dict[str, Any]]:
    """The paper's CPM-size study on every frame of the scenarios under `data` (a split or a
    scenario folder; every `every`-th frame of each scenario, at most max_frames frames):
    CpmSweepMeter.records().

    The model runs once per CAV and frame (predict_frame); the cooperative fields are drawn
    once per frame at the ego grid's cells and every threshold only changes the masks.
    threads: torch threads during the run (None: leave torch's setting).
    """
    meter = CpmSweepMeter(thresholds, res=res, u_coop=u_coop)
    frames = frame_list(Path(data), max_frames, every)
    maps: dict[int, BevRaster | None] = {}
    for si, scenario, fi in iter_frames(
        frames, threads=threads, progress=progress, desc="cpm sweep"
    ):
        if si not in maps:
            maps[si] = scenario.hd_map()
        frame = scenario.read_frame(fi)
        meter.add(frame, predict_frame(model, frame), maps[si])
    return meter.records()


def _series(records: Sequence[dict[str, Any]], layer: str, strategy: str, key: str) -> F64:
    rows = [r for r in records if r["layer"] == layer and r["strategy"] == strategy]
    v = [np.nan if r[key] is None else float(r[key]) for r in rows]
    return np.asarray(v, np.float64)


def plot_cpm_sweep(records: Sequence[dict[str, Any]], path: Path) -> Path:
    """PNG of the CPM-size figure: per layer, bytes per frame (log y; paper count and COMPACT
    of CPM_all and CPM_road, share-all as horizontal lines) and IoU_all (right axis, share-all
    dashed, share-all on CPM_road's map dotted) against u_ego."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 7.5), dpi=110)
    FigureCanvasAgg(fig)
    colours = {"road": ("#8fd18f", "#1f7a1f"), "object": ("#ffbf80", "#c05a00")}
    axes = fig.subplots(len(LAYERS), 1, sharex=True)
    for ax, layer in zip(axes, LAYERS, strict=True):
        light, dark = colours[layer]
        rows = [r for r in records if r["layer"] == layer]
        if not rows:
            ax.set_title(f"{layer}: no records")
            continue
        u = _series(records, layer, "all", "u_ego")
        iou_ax = ax.twinx()
        for s, c in (("all", light), ("road", dark)):
            name = "CPM_all" if s == "all" else "CPM_road (GT map)"
            for key, style, what in (
                ("bytes_paper", "-", "paper"),
                ("bytes_compact", ":", "compact"),
            ):
                y = _series(records, layer, s, key)
                ax.plot(u, np.where(y > 0, y, np.nan) / 1e3, style, color=c, marker="o", ms=3,
                        label=f"{name} {what}")  # fmt: skip
            iou_ax.plot(u, _series(records, layer, s, "iou_all"), "-", color=c, marker="s",
                        ms=3, alpha=0.6, label=f"{name} IoU_all (right)")  # fmt: skip
        for key, style, what in (("bytes_share_all", "--", "paper"),
                                 ("bytes_share_all_compact", "-.", "compact")):  # fmt: skip
            ax.axhline(
                float(rows[0][key]) / 1e3, ls=style, color="grey", label=f"share-all {what}"
            )
        share_iou = rows[0]["iou_all_share_all"]
        if share_iou is not None:
            iou_ax.axhline(
                share_iou, ls="--", color="black", lw=1, label="share-all IoU_all (right)"
            )
        on_map = next((r["iou_all_share_all_on_map"] for r in rows if r["strategy"] == "road"),
                      None)  # fmt: skip
        if on_map is not None:
            iou_ax.axhline(
                on_map, ls=":", color="black", lw=1, label="share-all on GT map IoU_all (right)"
            )
        if np.any(np.isfinite(_series(records, layer, "all", "bytes_paper"))):
            ax.set_yscale("log")
        ax.set_ylabel("KB per frame (sum over coops)")
        iou_ax.set_ylabel("IoU_all (%)")
        ax.set_title(f"{layer} layer, {rows[0]['frames']} frame(s)")
        ax.grid(True, which="both", alpha=0.3)
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = iou_ax.get_legend_handles_labels()
        # Outside the axes: the lines span the whole plot at every threshold.
        ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper left", bbox_to_anchor=(1.1, 1.0))
    axes[-1].set_xlabel("u_ego threshold")
    fig.subplots_adjust(left=0.08, right=0.72, top=0.95, bottom=0.08, hspace=0.25)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=fig.dpi)
    return path

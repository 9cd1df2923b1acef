"""The nodes' parameters: one dataclass per node, declared as ROS parameters (params.declare).

Defaults, descriptions, ranges and choices live here only; config/*.yaml repeat the defaults
for --params-file. Fields marked live change the running node (set_parameters; validated by
params.watch_live); the others are read-only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gevbev_ros.params import param

#: ego_node request modes (gevbev_core.cooperative.RequestMode values).
MODES = ("cpm_all", "cpm_road", "share_all")
#: cell evidence / keypoint encodings on the wire
ENCODINGS = ("compact", "float32")


@dataclass(frozen=True)
class SecurityParams:
    """Signed CPMs (gevbev_core.trust, docs/security.md)."""

    security: str = param(
        "off", "CPM signatures: off | sign (sign, check, accept all) | enforce (refuse failures)"
    )
    keys_dir: str = param("", "key store of gevbev keys init / issue (needed unless off)")


@dataclass(frozen=True)
class CavNodeParams(SecurityParams):
    cav_id: str = param("", "CAV id: frames are cav_<id>/lidar (required)")
    checkpoint: str = param("", "model checkpoint (.pt); empty: the shipped default weights")
    device: str = param("cpu", "torch device: cpu or cuda")
    threads: int = param(1, "torch CPU threads", lo=1, hi=64)
    head_precision: str = param(
        "fp32", "distribution heads' dense convs (bf16: faster on CPUs with bf16)",
        choices=("fp32", "bf16"),
    )  # fmt: skip
    grid_extent: float = param(50.0, "half size (m) of the map's raster grid", lo=5.0, hi=200.0)
    grid_resolution: float = param(0.4, "cell size (m) of the map's raster grid", lo=0.1, hi=2.0)
    intensity_scale: float = param(
        0.0, "factor on the clouds' intensity; 0: integer types / their maximum (uint8: /255, "
        "uint16: /65535), float as is (the model expects [0, 1])", lo=0.0, hi=1e6,
    )  # fmt: skip
    u_coop: float = param(
        1.0, "answer requested cells where u < u_coop (live)", lo=0.01, hi=1.0, live=True
    )
    cpm_encoding: str = param(
        "compact", "CPM cell evidence encoding (live)", choices=ENCODINGS, live=True
    )
    keypoint_encoding: str = param(
        "compact", "stage-two keypoints on the wire (live)", choices=ENCODINGS, live=True
    )
    keep_frames: int = param(10, "recent predictions kept to answer requests", lo=1, hi=200)
    max_points: int = param(
        2_000_000, "clouds with more points are refused (memory bound)", lo=1, hi=100_000_000
    )
    max_keypoints: int = param(
        0, "stage-two keypoints shared per frame at most; 0: the model's own cap", lo=0, hi=65536
    )
    publish_cells: bool = param(True, "add the observed-cell raster to the map message")
    cpm_reliability: str = param("reliable", "CPM request / response QoS: reliable | best_effort")
    cpm_lifespan_ms: float = param(
        0.0, "lifespan of the responses (ms; the ego's deadline); 0: unlimited", lo=0.0, hi=1e5
    )
    publish_viewer_layers: bool = param(True, "publish OccupancyGrid / MarkerArray layers")
    summary_period: float = param(
        5.0, "seconds between summary log lines and /diagnostics", lo=0.5, hi=3600.0
    )
    input_timeout: float = param(
        10.0, "/diagnostics ERROR when no cloud arrived for this long (s)", lo=0.5, hi=3600.0
    )


@dataclass(frozen=True)
class EgoCarParams:
    """The ego's own car (gevbev_core.boxes.ego): a box of ego_length x ego_width m centred
    ego_offset_x m ahead of the LiDAR; dropped from the fused boxes, its cells not scored."""

    ego_length: float = param(
        4.41, "length (m) of the ego's own car: dropped from the fused boxes", lo=0.5, hi=30.0
    )
    ego_width: float = param(
        1.98, "width (m) of the ego's own car: dropped from the fused boxes", lo=0.3, hi=5.0
    )
    ego_offset_x: float = param(
        0.0, "how far (m) the centre of the ego's car lies ahead of its LiDAR", lo=-15.0, hi=15.0
    )

    def ego_box(self) -> np.ndarray:
        """Float64[7]: the ego's car in its sensor frame (BEV: z and height do not count)."""
        return np.array([self.ego_offset_x, 0.0, 0.0, self.ego_length, self.ego_width, 1.6, 0.0])


@dataclass(frozen=True)
class EgoNodeParams(EgoCarParams, SecurityParams):
    ego_id: str = param("", "the ego CAV id (its frame is cav_<id>/lidar)")
    cavs: list[str] = param([""], "cooperative CAV ids expected to answer (for 'missing')")  # noqa: RUF009
    modes: list[str] = param(list(MODES), "request modes; the first is the fused output")  # noqa: RUF009
    u_ego: float = param(
        0.5, "request cells where the ego's u >= u_ego (live)", lo=0.0, hi=1.0, live=True
    )
    deadline_ms: float = param(
        50.0, "responses later than this after the request are dropped (live)",
        lo=1.0, hi=10000.0, live=True,
    )  # fmt: skip
    grid_extent: float = param(50.0, "half size (m) of the request grid", lo=5.0, hi=200.0)
    grid_resolution: float = param(0.4, "cell size (m) of the request grid", lo=0.1, hi=2.0)
    summary_period: float = param(
        5.0, "seconds between summary log lines and /diagnostics", lo=0.5, hi=3600.0
    )
    input_timeout: float = param(
        10.0, "/diagnostics ERROR when no own map arrived for this long (s)", lo=0.5, hi=3600.0
    )
    checkpoint: str = param(
        "", "checkpoint whose stage-two RoI head refines the fused boxes; empty: shipped weights"
    )
    stage_two: bool = param(
        True, "ask the primary mode's responses for keypoints and refine the fused boxes"
    )
    cpm_reliability: str = param("reliable", "CPM request / response QoS: reliable | best_effort")
    adaptive_budget: bool = param(
        False, "ask each CAV for at most the bytes the link delivered before the deadline"
    )
    link_rate_mbit: float = param(
        0.0,
        "the radio's nominal data rate (Mbit/s), shared by the answering CAVs: with "
        "adaptive_budget the first request's budget is a cautious share of what it carries "
        "by the deadline (BudgetEstimator.for_link; 0: unknown, the first request is unlimited)",
        lo=0.0,
        hi=100000.0,
    )


@dataclass(frozen=True)
class GtMonitorParams(EgoCarParams):
    ego_id: str = param("", "the ego CAV id (required)")
    modes: list[str] = param(list(MODES), "request modes to score")  # noqa: RUF009
    grid_extent: float = param(50.0, "half size (m) of the ego's grid", lo=5.0, hi=200.0)
    grid_resolution: float = param(0.4, "cell size (m) of the ego's grid", lo=0.1, hi=2.0)
    input_wait_s: float = param(
        5.0,
        "how long a fused map waits for the ego's own map and the ground truth of its frame "
        "before it is scored with what is there (s)",
        lo=0.0,
        hi=600.0,
    )

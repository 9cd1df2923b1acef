"""One fused frame as the viewers show it: captured from the viewer topics, drawn to a PNG.

ViewerCapture subscribes to what config/gevbev.rviz shows: the ego's fused road layer
/ego/viewer/road_confidence (nav_msgs/OccupancyGrid, percent, -1 unobserved, in
cav_<ego>/lidar), the fused boxes /ego/viewer/boxes (MarkerArray, cav_<ego>/lidar), the ground
truth /gt/objects/markers (MarkerArray, map), the ego's cloud /cav_<ego>/lidar/points
(cav_<ego>/lidar) and the bag's TF tree (/tf, /tf_static), and assembles the frame of one
stamp. The ego publishes its viewer topics only while they have a subscriber, so the capture
must be running before that frame is fused (tools/render_viewer.py starts it with the demo).
render_png draws the frame in the ego's LiDAR frame; the ground truth is moved there through
TF (map -> cav_<ego>/base_link -> cav_<ego>/lidar at the frame's stamp).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gevbev_core.data.types import Boxes3D, GridSpec

__all__ = ["ViewerCapture", "ViewerFrame", "render_png"]


@dataclass(frozen=True)
class ViewerFrame:
    """One frame in the ego's LiDAR frame `frame_id`.

    confidence: int8[H, W] fused road confidence in percent, -1 unobserved, on `grid` (rows
    along +y); fused / truth: boxes in frame_id; points: float32[N, 3] the ego's cloud.
    """

    stamp_ns: int
    frame_id: str
    confidence: NDArray[np.int8]
    grid: GridSpec
    fused: Boxes3D
    truth: Boxes3D
    points: NDArray[np.float32]


def _stamp(header: Any) -> int:
    from gevbev_ros.bridge.geometry import ns_from_time

    return ns_from_time(header.stamp)


class ViewerCapture:
    """Collects the viewer topics of the ego `ego_id` and calls on_frame once with the frame
    stamped stamp_ns: when its grid, cloud, ground truth and TF are in, and its fused boxes
    (or a later grid: the ego had no boxes to fuse)."""

    def __init__(
        self,
        node: Any,
        ego_id: str,
        stamp_ns: int,
        on_frame: Callable[[ViewerFrame], None],
    ) -> None:
        from nav_msgs.msg import OccupancyGrid
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2
        from tf2_msgs.msg import TFMessage
        from visualization_msgs.msg import MarkerArray

        from gevbev_core.data.types import lidar_frame_id
        from gevbev_ros.bridge.msgtypes import default_qos
        from gevbev_ros.bridge.tf import TfBuffer

        self.stamp_ns, self.on_frame = stamp_ns, on_frame
        self.frame_id = lidar_frame_id(ego_id)
        self.tf = TfBuffer()
        self.parts: dict[str, Any] = {}
        self.later_grid = False
        self.done = False
        subscribe = node.create_subscription

        def sub(cls: Any, type_name: str, topic: str, callback: Callable[[Any], None]) -> None:
            subscribe(cls, topic, callback, default_qos(type_name, topic))

        # the viewer grids are volatile, unlike the latched OccupancyGrid of the HD map
        grid_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        subscribe(OccupancyGrid, "/ego/viewer/road_confidence", self._grid, grid_qos)
        markers = "visualization_msgs/msg/MarkerArray"
        sub(MarkerArray, markers, "/ego/viewer/boxes", self._markers("fused"))
        sub(MarkerArray, markers, "/gt/objects/markers", self._markers("truth"))
        cloud = "sensor_msgs/msg/PointCloud2"
        sub(PointCloud2, cloud, f"/cav_{ego_id}/lidar/points", self._cloud)
        sub(TFMessage, "tf2_msgs/msg/TFMessage", "/tf", self._tf(False))
        sub(TFMessage, "tf2_msgs/msg/TFMessage", "/tf_static", self._tf(True))

    def _grid(self, msg: Any) -> None:
        stamp = _stamp(msg.header)
        if stamp == self.stamp_ns:
            self.parts["grid"] = msg
        elif stamp > self.stamp_ns:
            self.later_grid = True
        self._try()

    def _markers(self, part: str) -> Callable[[Any], None]:
        def keep(msg: Any) -> None:
            if msg.markers and _stamp(msg.markers[0].header) == self.stamp_ns:
                self.parts[part] = msg
                self._try()

        return keep

    def _cloud(self, msg: Any) -> None:
        if _stamp(msg.header) == self.stamp_ns:
            self.parts["cloud"] = msg
            self._try()

    def _tf(self, static: bool) -> Callable[[Any], None]:
        def keep(msg: Any) -> None:
            self.tf.add(msg, static)
            self._try()

        return keep

    def _try(self) -> None:
        from gevbev_ros.bridge.boxes import boxes_from_markers
        from gevbev_ros.bridge.grid import occupancy_grid_values
        from gevbev_ros.bridge.pointcloud import from_pointcloud2

        if self.done or not {"grid", "cloud", "truth"} <= set(self.parts):
            return
        if "fused" not in self.parts and not self.later_grid:
            return
        t_map_from_lidar = self.tf.lookup("map", self.frame_id, self.stamp_ns)
        if t_map_from_lidar is None:
            return
        grid_msg = self.parts["grid"]
        if grid_msg.header.frame_id != self.frame_id:
            raise ValueError(
                f"/ego/viewer/road_confidence in {grid_msg.header.frame_id!r}, "
                f"expected {self.frame_id!r}"
            )
        values, grid = occupancy_grid_values(grid_msg)
        truth = boxes_from_markers(self.parts["truth"])
        fused = (
            boxes_from_markers(self.parts["fused"])
            if "fused" in self.parts
            else Boxes3D.empty(self.frame_id)
        )
        if fused.frame_id != self.frame_id:
            raise ValueError(
                f"/ego/viewer/boxes in {fused.frame_id!r}, expected {self.frame_id!r}"
            )
        self.done = True
        self.on_frame(
            ViewerFrame(
                stamp_ns=self.stamp_ns,
                frame_id=self.frame_id,
                confidence=values,
                grid=grid,
                fused=fused,
                truth=truth.transformed(
                    np.asarray(np.linalg.inv(t_map_from_lidar), np.float64), self.frame_id
                ),
                points=from_pointcloud2(self.parts["cloud"]).xyz,
            )
        )


def render_png(frame: ViewerFrame, path: Path, title: str) -> Path:
    """The frame as a PNG: road confidence (viridis, unobserved blank), the ego's LiDAR points,
    ground-truth boxes (green) and fused boxes (red), axes in metres of frame.frame_id."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from gevbev_core.boxes.ops import box_corners_bev

    g = frame.grid
    extent = (
        g.origin_x,
        g.origin_x + g.width * g.resolution,
        g.origin_y,
        g.origin_y + g.height * g.resolution,
    )
    fig, ax = plt.subplots(figsize=(8.0, 7.0), dpi=120)
    shown = np.ma.masked_less(frame.confidence, 0)
    image = ax.imshow(
        shown, origin="lower", extent=extent, cmap="viridis", vmin=0, vmax=100,
        interpolation="nearest",
    )  # fmt: skip
    fig.colorbar(image, ax=ax, shrink=0.8, label="fused road confidence (%); dark: unobserved")
    pts = frame.points[:: max(1, len(frame.points) // 20_000)]
    ax.scatter(pts[:, 0], pts[:, 1], s=0.3, c="white", alpha=0.5, linewidths=0)
    for boxes, color, style in ((frame.truth, "lime", "-"), (frame.fused, "red", "--")):
        for corners in box_corners_bev(boxes.data) if len(boxes) else []:
            ring = np.vstack([corners, corners[:1]])
            ax.plot(ring[:, 0], ring[:, 1], color=color, linestyle=style, linewidth=1.0)
    ax.plot([0.0], [0.0], marker=">", color="orange", markersize=9, linestyle="none")
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_facecolor("0.15")
    ax.set_xlabel(f"x (m, {frame.frame_id})")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    ax.legend(
        handles=[
            Line2D([], [], color="lime", label=f"ground truth ({len(frame.truth)})"),
            Line2D([], [], color="red", linestyle="--", label=f"fused boxes ({len(frame.fused)})"),
            Line2D([], [], color="white", marker=".", linestyle="none", label="ego LiDAR"),
            Line2D([], [], color="orange", marker=">", linestyle="none", label="ego"),
        ],
        loc="upper right",
        fontsize=7,
        framealpha=0.6,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path

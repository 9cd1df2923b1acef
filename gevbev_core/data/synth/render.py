"""A picture of one synthetic frame: the ego's cloud over its road raster, and all CAVs fused."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gevbev_core.data.synth.generate import BEV_GRID, SynthScenario, hd_map, render_frame
from gevbev_core.data.types import Boxes3D


def _box_lines(boxes: Boxes3D) -> list[np.ndarray]:
    out = []
    for x, y, _, length, w, _, yaw in boxes.data:
        c, s = np.cos(yaw), np.sin(yaw)
        pts = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1], [1, 1]]) * [length / 2, w / 2]
        out.append(pts @ np.array([[c, s], [-s, c]]) + [x, y])
    return out


def render_scene_png(sc: SynthScenario, k: int, path: str | Path) -> None:
    """Write a two-panel PNG of frame k of `sc` (needs matplotlib)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cavs = render_frame(sc, k)
    ego = cavs[0]
    inv = np.asarray(np.linalg.inv(ego.lidar_pose), np.float64)
    fig, axes = plt.subplots(1, 2, figsize=(16, 8), dpi=100)
    ax = axes[0]
    g = BEV_GRID
    ext = (
        g.origin_x,
        g.origin_x + g.width * g.resolution,
        g.origin_y,
        g.origin_y + g.height * g.resolution,
    )
    assert ego.road is not None and ego.vehicles is not None
    bg = np.where(ego.road.mask, 0.82, 0.97)
    ax.imshow(bg, origin="lower", extent=ext, cmap="gray", vmin=0, vmax=1)
    p = ego.points.xyz
    near = (np.abs(p[:, 0]) < 50) & (np.abs(p[:, 1]) < 50)
    sca = ax.scatter(p[near, 0], p[near, 1], c=ego.points.intensity[near], s=0.15, cmap="viridis",
                     vmin=0, vmax=0.6, rasterized=True)  # fmt: skip
    for line in _box_lines(ego.objects.transformed(inv, "ego")):
        ax.plot(line[:, 0], line[:, 1], "r-", lw=1.0)
    for c in cavs[1:]:
        q = inv @ c.lidar_pose[:, 3]
        ax.plot(q[0], q[1], "m^", ms=11, mec="k")
    ax.plot(0, 0, "k^", ms=12)
    ax.set_xlim(-50, 50)
    ax.set_ylim(-50, 50)
    ax.set_title(f"ego {ego.cav_id}: {len(ego.points)} points (colour: intensity), road grey, "
                 f"{len(ego.objects)} seen vehicles (red)", fontsize=10)  # fmt: skip
    fig.colorbar(sca, ax=ax, fraction=0.04, label="intensity")
    ax = axes[1]
    hd = hd_map(sc.town)
    cx, cy = ego.lidar_pose[0, 3], ego.lidar_pose[1, 3]
    hg = hd.grid
    hext = (hg.origin_x, hg.origin_x + hg.width * hg.resolution, hg.origin_y,
            hg.origin_y + hg.height * hg.resolution)  # fmt: skip
    ax.imshow(np.where(hd.mask, 0.82, 0.97), origin="lower", extent=hext, cmap="gray", vmin=0,
              vmax=1)  # fmt: skip
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown"]
    for j, c in enumerate(cavs):
        w = c.points.xyz.astype(np.float64) @ c.lidar_pose[:3, :3].T + c.lidar_pose[:3, 3]
        ax.scatter(w[::2, 0], w[::2, 1], s=0.1, c=colours[j % 5], rasterized=True)
        ax.plot(c.lidar_pose[0, 3], c.lidar_pose[1, 3], "^", ms=11, c=colours[j % 5], mec="k",
                label=f"CAV {c.cav_id}{' (ego)' if j == 0 else ''}")  # fmt: skip
    ax.set_xlim(cx - 90, cx + 90)
    ax.set_ylim(cy - 90, cy + 90)
    ax.legend(loc="upper right", fontsize=9)
    ax.set_title(f"{sc.name}: {len(cavs)} CAVs fused in the world frame over the HD map",
                 fontsize=10)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)

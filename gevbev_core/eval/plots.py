"""PNG figures of the evaluation: per-frame maps and overlay, calibration, localization noise."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from numpy.typing import NDArray

from gevbev_core.boxes.ops import points_in_any_box
from gevbev_core.eval.frame import LAYERS, FrameMaps
from gevbev_core.eval.metrics import Metrics

__all__ = ["ROAD_U_THRESHOLD", "plot_calibration", "plot_frame", "plot_loc_noise"]

F64 = NDArray[np.float64]
#: The overlay highlights road cells classified as road with u under this (paper's figure).
ROAD_U_THRESHOLD = 0.7
_UNOBSERVED = "black"


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=fig.dpi)
    return path


def _raster(values: NDArray[Any], frame: FrameMaps) -> NDArray[Any]:
    return np.asarray(values).reshape(frame.grid.height, frame.grid.width)


def _extent(frame: FrameMaps) -> tuple[float, float, float, float]:
    g = frame.grid
    x0, y0 = g.origin_x, g.origin_y
    return (x0, x0 + g.width * g.resolution, y0, y0 + g.height * g.resolution)


def _image(
    ax: Axes,
    frame: FrameMaps,
    values: NDArray[Any],
    mask: NDArray[np.bool_],
    *,
    cmap: str,
    title: str,
) -> None:
    # x (forward) to the right, y (left) up: the REP-103 ego frame seen from above.
    data = np.ma.masked_array(_raster(values, frame).astype(np.float64), ~_raster(mask, frame))
    cm = ListedColormap(["#202020", "#f0f0f0"]) if cmap == "binary" else colormaps[cmap]
    cm = cm.with_extremes(bad=_UNOBSERVED)
    im = ax.imshow(
        data,
        origin="lower",
        extent=_extent(frame),
        cmap=cm,
        vmin=0.0,
        vmax=1.0,
        interpolation="nearest",
    )
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if cmap != "binary":
        ax.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.03)


def _corners(box: F64) -> F64:
    c, s = np.cos(box[6]), np.sin(box[6])
    hl, hw = box[3] / 2, box[4] / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw], [hl, hw]])
    return np.asarray(local @ np.array([[c, s], [-s, c]]) + box[:2], np.float64)


def _boxes(ax: Axes, boxes: F64, color: str, label: str, style: str = "-") -> None:
    for n, b in enumerate(np.asarray(boxes, np.float64).reshape(-1, 7)):
        xy = _corners(b)
        ax.plot(xy[:, 0], xy[:, 1], style, color=color, lw=1.0, label=label if n == 0 else None)
        # Heading bar: centre to the middle of the front edge, thick.
        front = b[:2] + b[3] / 2 * np.array([np.cos(b[6]), np.sin(b[6])])
        ax.plot([b[0], front[0]], [b[1], front[1]], "-", color=color, lw=2.2)


def plot_frame(frame: FrameMaps, out_dir: Path, *, kind: str = "fused") -> list[Path]:
    """Two PNGs of one frame's `kind` maps ("fused" or "ego_only") into out_dir:

    <scenario>_<frame>_<kind>_maps.png: per layer the uncertainty u (light = certain, black =
    unobserved), the confidence p_fg (black = unobserved) and the GT (black = not evaluated);
    <scenario>_<frame>_<kind>_overlay.png: the points of all CAVs (ego frame), road cells with
    p_fg > p_bg and u < ROAD_U_THRESHOLD, the object confidence p_fg at the cells inside
    predicted or GT boxes (cyan low, magenta high), predicted (red, dashed) and GT (green)
    boxes with heading bars.
    """
    maps = frame.maps(kind)
    stem = f"{frame.scenario}_{frame.frame_index:06d}_{kind}"
    out_dir = Path(out_dir)
    what = f"fused ({len(frame.cav_ids)} CAVs)" if kind == "fused" else "ego-only"
    fig = Figure(figsize=(15, 9.6), dpi=90)
    axes = fig.subplots(2, 3)
    gts = {"road": (frame.road_gt, frame.road_valid), "object": (frame.object_gt, None)}
    for r, name in enumerate(LAYERS):
        lm = maps.layer(name)
        gt, valid = gts[name]
        valid = np.ones_like(gt) if valid is None else valid
        _image(axes[r, 0], frame, lm.unc, lm.observed, cmap="viridis_r", title=f"{name}: u")
        _image(axes[r, 1], frame, lm.confidence, lm.observed, cmap="plasma", title=f"{name}: p_fg")
        _image(axes[r, 2], frame, gt, valid, cmap="binary", title=f"{name}: ground truth")
    fig.suptitle(f"{frame.scenario} frame {frame.frame_index}: {what}, black = unobserved")
    fig.tight_layout()
    paths = [_save(fig, out_dir / f"{stem}_maps.png")]

    fig = Figure(figsize=(10, 10), dpi=100)
    ax = fig.subplots()
    ax.set_facecolor("#101010")
    road = maps.road.positive & (maps.road.unc < ROAD_U_THRESHOLD)
    ax.imshow(
        np.ma.masked_array(np.ones(road.shape), ~road).reshape(frame.grid.height, -1),
        origin="lower",
        extent=_extent(frame),
        cmap=ListedColormap(["#8a7a55"]),
        vmin=0,
        vmax=1,
        interpolation="nearest",
    )
    pts = frame.points[:: max(1, len(frame.points) // 80000)]
    ax.scatter(pts[:, 0], pts[:, 1], s=0.3, c="#b0b0b0", marker=".", linewidths=0, alpha=0.7)
    boxes = np.concatenate([maps.boxes.reshape(-1, 7), frame.gt_boxes.reshape(-1, 7)])
    inside = points_in_any_box(frame.grid.cell_centers(), boxes) & maps.object.observed
    im = ax.imshow(
        np.ma.masked_array(maps.object.confidence, ~inside).reshape(frame.grid.height, -1),
        origin="lower",
        extent=_extent(frame),
        cmap="cool",
        vmin=0,
        vmax=1,
        interpolation="nearest",
    )
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03, label="object p_fg inside boxes")
    _boxes(ax, frame.gt_boxes, "#33dd33", "GT")
    _boxes(ax, maps.boxes, "#ff3333", "predicted", "--")
    x0, x1, y0, y1 = _extent(frame)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if len(frame.gt_boxes) or len(maps.boxes):
        ax.legend(loc="upper right", fontsize=8)
    ax.set_title(
        f"{frame.scenario} frame {frame.frame_index}, {what}: road (p_fg > p_bg, "
        f"u < {ROAD_U_THRESHOLD}), {len(maps.boxes)} predicted / {len(frame.gt_boxes)} GT boxes",
        fontsize=10,
    )
    fig.tight_layout()
    paths.append(_save(fig, out_dir / f"{stem}_overlay.png"))
    return paths


#: One calibration curve: label, bin centres u, accuracy per bin (nan: empty), average offset.
Curve = tuple[str, NDArray[np.float64], NDArray[np.float64], float]


def _calibration_figure(
    curves: dict[str, list[Curve]], titles: dict[str, str], path: Path
) -> Path:
    """Accuracy vs uncertainty, one panel per layer, with the ideal acc = 1 - u/2."""
    fig = Figure(figsize=(10, 4.6), dpi=100)
    axes = fig.subplots(1, len(curves))
    u = np.linspace(0, 1, 11)
    for ax, (layer, layer_curves) in zip(axes, curves.items(), strict=True):
        ax.plot(u, 1 - u / 2, "--", color="black", lw=1, label="ideal 1 - u/2")
        for label, centres, acc, offset in layer_curves:
            ax.plot(centres, acc, "o-", ms=4, label=f"{label} (offset {offset:.3f})")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("uncertainty u")
        ax.set_ylabel("class-balanced accuracy")
        ax.set_title(titles[layer])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_calibration(metrics: Metrics, path: Path) -> Path:
    """Accuracy vs uncertainty per layer (fused and ego-only) with the ideal acc = 1 - u/2."""
    kinds = {"fused": metrics.fused.curves(), "ego-only": metrics.ego_only.curves()}
    curves = {
        name: [
            (kind, cv[name].bin_centers, cv[name].accuracy, cv[name].average_offset)
            for kind, cv in kinds.items()
        ]
        for name in LAYERS
    }
    return _calibration_figure(curves, {n: f"{n}: calibration" for n in LAYERS}, path)


def plot_calibration_results(results: dict[str, dict[str, Any]], path: Path) -> Path:
    """The fused calibration curves of several `gevbev eval` JSON results (name -> result)
    in one figure, per layer."""
    curves = {
        name: [
            (
                label,
                np.asarray(r["calibration"][name]["u"], np.float64),
                np.array(r["calibration"][name]["accuracy"], np.float64),  # None -> nan
                float(r[name]["calibration_offset"]),
            )
            for label, r in results.items()
        ]
        for name in LAYERS
    }
    frames = {r["frames"] for r in results.values()}
    n = f", {frames.pop()} frames" if len(frames) == 1 else ""
    return _calibration_figure(curves, {k: f"{k}: fused calibration{n}" for k in LAYERS}, path)


def plot_loc_noise(results: Sequence[dict[str, Any]], path: Path) -> Path:
    """IoU_all (%) per layer vs the localization-noise level (translation m bottom axis,
    rotation deg top axis), fused; the ego-only IoU_all as a dotted reference."""
    t = [float(r["loc_noise"][0]) for r in results]
    rot = [float(r["loc_noise"][1]) for r in results]
    x = np.arange(len(results))
    fig = Figure(figsize=(7, 4.6), dpi=100)
    ax = fig.subplots()
    for name, color in zip(LAYERS, ("tab:blue", "tab:orange"), strict=True):
        y = [np.nan if r[name]["iou_all"] is None else r[name]["iou_all"] for r in results]
        ax.plot(x, y, "o-", color=color, label=f"{name} fused")
        ego = results[0]["ego_only"][name]["iou_all"]
        if ego is not None:
            ax.axhline(ego, ls=":", color=color, label=f"{name} ego-only")
    ax.set_xticks(x, [f"{v:g}" for v in t])
    ax.set_xlabel("translation sigma (m)")
    ax.set_ylabel("IoU_all (%)")
    top = ax.secondary_xaxis("top")
    top.set_xticks(x, [f"{v:g}" for v in rot])
    top.set_xlabel("rotation sigma (deg)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"localization noise ({results[0]['variant']}, {results[0]['frames']} frames)")
    fig.tight_layout()
    return _save(fig, Path(path))

"""BEV ground-truth PNGs (GevBEV `_bev.png`, CoBEVT `_bev_static/_dynamic.png`) and the HD map."""

# Per-frame BEV images (both GevBEV's and CoBEVT's) are ego-centred top-down pictures over
# +-50 m with the vehicle heading UP: image row 0 is the front (x = +50 m), column 0 is the
# vehicle's LEFT (REP-103 y = +50 m, CARLA y = -50 m). For an H x W image, res = 100 / W:
#   pixel (i, j) covers x in [50 - (i+1) res, 50 - i res), y_rep in [50 - (j+1) res, 50 - j res)
# so with GridSpec.centered(50, res) (row = y, col = x, both increasing):
#   mask[r, c] = image[H - 1 - c, W - 1 - r],   i.e. mask = image[::-1, ::-1].T.
# This is how OpenCDA's MapManager draws CoBEVT's images (col = y_carla * ppm + W/2,
# row = -x * ppm + H/2) and what GevBEV's loader implies: it flips the rows of `_bev.png`
# (cv2.imread(...)[::-1]) and reads array index 0 as x, index 1 as CARLA y. Cell edges are
# taken on multiples of res (the renderers' half-pixel conventions differ by res/2 at most).
# `_bev.png` is RGB: road in the blue channel, vehicles in green; CoBEVT's images are one
# layer each, any channel set. A pixel is set when its channel value is >= 128.
#
# HD map (whole town, frame "map", REP-103), like a ROS map_server map: `hd_map.png`
# (8-bit grey, 255 = road) plus `hd_map.yaml` with image, resolution (m), origin
# [x, y, yaw=0] of the lower-left corner, width, height, frame_id, layer. PNG row 0 is the TOP
# (largest y), so mask = png[::-1]. The map is already in REP-103: y is CARLA's -y.

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray
from PIL import Image

from gevbev_core.data.types import BevRaster, GridSpec
from gevbev_core.errors import DataFormatError

__all__ = [
    "BEV_EXTENT_M",
    "HD_MAP_IMAGE",
    "HD_MAP_YAML",
    "image_to_mask",
    "mask_to_image",
    "read_cobevt_bev_png",
    "read_gevbev_bev_png",
    "read_hd_map",
    "write_gevbev_bev_png",
    "write_hd_map",
]

BEV_EXTENT_M = 50.0
HD_MAP_IMAGE = "hd_map.png"
HD_MAP_YAML = "hd_map.yaml"
_ON = 128


def mask_to_image(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Bool[H, W] image layout (row 0 = front, col 0 = left) of a grid mask [rows=y, cols=x]."""
    return np.ascontiguousarray(mask.T[::-1, ::-1])


def image_to_mask(image: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Bool[rows=y, cols=x] grid mask of an image layer; inverse of mask_to_image."""
    return np.ascontiguousarray(image[::-1, ::-1].T)


def _load_png(path: Path) -> NDArray[np.uint8]:
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"), np.uint8)
    except OSError as e:
        raise DataFormatError(f"{path}: cannot read PNG ({e})") from e


def _square_grid(path: Path, img: NDArray[np.uint8]) -> GridSpec:
    h, w = img.shape[:2]
    if h != w:
        raise DataFormatError(f"{path}: BEV image must be square, got {h} x {w}")
    return GridSpec.centered(BEV_EXTENT_M, 2 * BEV_EXTENT_M / w)


def read_gevbev_bev_png(path: str | Path, frame_id: str) -> tuple[BevRaster, BevRaster]:
    """(road, vehicles) rasters in the sensor frame `frame_id` from a GevBEV `_bev.png`."""
    p = Path(path)
    img = _load_png(p)
    grid = _square_grid(p, img)
    road = BevRaster(image_to_mask(img[..., 2] >= _ON), grid, frame_id)
    vehicles = BevRaster(image_to_mask(img[..., 1] >= _ON), grid, frame_id)
    return road, vehicles


def read_cobevt_bev_png(path: str | Path, frame_id: str) -> BevRaster:
    """One-layer raster (any channel set) from a CoBEVT `_bev_static.png` / `_bev_dynamic.png`."""
    p = Path(path)
    img = _load_png(p)
    return BevRaster(image_to_mask(img.max(axis=2) >= _ON), _square_grid(p, img), frame_id)


def _check_centered(r: BevRaster, what: str) -> None:
    g = r.grid
    half = g.width * g.resolution / 2
    if (
        g.width != g.height
        or not np.isclose(g.origin_x, -half)
        or not np.isclose(g.origin_y, -half)
        or not np.isclose(half, BEV_EXTENT_M)
    ):
        raise ValueError(
            f"{what} raster must be a square grid centred on the sensor over +-{BEV_EXTENT_M} m "
            f"(GridSpec.centered), got {g}"
        )


def write_gevbev_bev_png(
    path: str | Path, road: BevRaster | None, vehicles: BevRaster | None
) -> None:
    """Write a GevBEV-style RGB `_bev.png` (road blue, vehicles green, red 0).

    At least one layer must be given; both must share one centred square grid.
    """
    layers = [r for r in (road, vehicles) if r is not None]
    if not layers:
        raise ValueError("write_gevbev_bev_png needs a road or a vehicles raster")
    for r, name in ((road, "road"), (vehicles, "vehicles")):
        if r is not None:
            _check_centered(r, name)
    if road is not None and vehicles is not None and road.grid != vehicles.grid:
        raise ValueError(f"road grid {road.grid} != vehicles grid {vehicles.grid}")
    g = layers[0].grid
    img = np.zeros((g.height, g.width, 3), np.uint8)
    if vehicles is not None:
        img[..., 1] = mask_to_image(vehicles.mask) * np.uint8(255)
    if road is not None:
        img[..., 2] = mask_to_image(road.mask) * np.uint8(255)
    Image.fromarray(img, "RGB").save(Path(path))


def write_hd_map(scenario_dir: str | Path, raster: BevRaster) -> None:
    """Write the town's road raster (frame "map") as hd_map.png + hd_map.yaml in scenario_dir."""
    if raster.frame_id != "map":
        raise ValueError(f"the HD map must be in frame 'map', got {raster.frame_id!r}")
    d = Path(scenario_dir)
    d.mkdir(parents=True, exist_ok=True)
    g = raster.grid
    Image.fromarray(raster.mask[::-1].astype(np.uint8) * np.uint8(255), "L").save(d / HD_MAP_IMAGE)
    meta: dict[str, Any] = {
        "image": HD_MAP_IMAGE,
        "resolution": float(g.resolution),
        "origin": [float(g.origin_x), float(g.origin_y), 0.0],
        "width": int(g.width),
        "height": int(g.height),
        "frame_id": "map",
        "layer": "road",
    }
    (d / HD_MAP_YAML).write_text(yaml.safe_dump(meta, default_flow_style=False, sort_keys=True))


def read_hd_map(scenario_dir: str | Path) -> BevRaster | None:
    """The scenario's HD-map road raster (frame "map"), or None when hd_map.yaml is absent."""
    d = Path(scenario_dir)
    meta_path = d / HD_MAP_YAML
    if not meta_path.exists():
        return None
    try:
        meta = yaml.safe_load(meta_path.read_text())
        res = float(meta["resolution"])
        ox, oy = (float(v) for v in meta["origin"][:2])
        image = str(meta.get("image", HD_MAP_IMAGE))
    except (yaml.YAMLError, KeyError, TypeError, ValueError, IndexError) as e:
        raise DataFormatError(
            f"{meta_path}: needs resolution (m) and origin [x, y, yaw] ({type(e).__name__}: {e})"
        ) from e
    img_path = d / image
    try:
        with Image.open(img_path) as im:
            grey = np.asarray(im.convert("L"), np.uint8)
    except OSError as e:
        raise DataFormatError(
            f"{img_path}: cannot read the HD-map PNG named in {meta_path}"
        ) from e
    h, w = grey.shape
    for key, val in (("width", w), ("height", h)):
        if key in meta and int(meta[key]) != val:
            raise DataFormatError(f"{meta_path}: {key} {meta[key]} but {img_path} has {val}")
    return BevRaster(np.ascontiguousarray(grey[::-1] >= _ON), GridSpec(res, w, h, ox, oy), "map")

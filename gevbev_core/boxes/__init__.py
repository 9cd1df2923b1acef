"""Oriented 3D box ops: anchor encoding, corners, rotated IoU, NMS, points in boxes."""

from gevbev_core.boxes.ops import (
    box_corners_3d,
    box_corners_bev,
    boxes_iou_3d,
    boxes_iou_bev,
    decode_boxes,
    enclosing_aabb_bev,
    encode_boxes,
    nms_bev,
    points_in_any_box,
    points_in_boxes,
)

__all__ = [
    "box_corners_3d",
    "box_corners_bev",
    "boxes_iou_3d",
    "boxes_iou_bev",
    "decode_boxes",
    "enclosing_aabb_bev",
    "encode_boxes",
    "nms_bev",
    "points_in_any_box",
    "points_in_boxes",
]

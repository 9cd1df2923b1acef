"""The heads: detection (det, anchors), evidential distribution heads (dist, dist_draw,
dist_expand, dist_fields), training targets, stage-two keypoints and the RoI head (roi)."""

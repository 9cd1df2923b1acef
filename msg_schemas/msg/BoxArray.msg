# 3D boxes as parallel arrays (N boxes) in header.frame_id (REP-103: x forward, y left, z up).
# A box is its centre, its size along its own x (length), y (width), z (height) and its yaw
# about +z (rad, counter-clockwise from +x).

uint8 LABEL_CAR = 0
uint8 LABEL_VAN = 1
uint8 LABEL_TRUCK = 2
uint8 LABEL_BUS = 3
uint8 LABEL_UNKNOWN = 255

std_msgs/Header header
float32[] centers      # [N * 3] m
float32[] sizes        # [N * 3] m (l, w, h), full sizes
float32[] yaws         # [N] rad
float32[] scores       # [N] confidence 0..1 (1 for ground truth)
int32[] ids            # [N] object / track id, -1 if unknown
uint8[] labels         # [N] LABEL_*

# Ground-truth evaluation of one fused map (gt_monitor; production nodes need no ground truth).
# header.stamp: the ego's LiDAR frame time; header.frame_id: the ego's sensor frame.
# IoU_all in percent over the ego's grid (NaN where the ground truth is missing).

std_msgs/Header header
string ego_id
string mode                      # request mode of the fused map: cpm_all, cpm_road, share_all
float32 iou_road                 # fused map vs the HD map's road cells
float32 iou_object               # fused map vs the cells inside ground-truth boxes
float32 iou_road_ego_only        # the ego's own map alone, same grid and ground truth
float32 iou_object_ego_only

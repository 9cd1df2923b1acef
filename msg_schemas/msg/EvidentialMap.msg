# Evidential BEV map of one CAV for one LiDAR frame (both layers).
# header.frame_id: the frame the map is expressed in (a CAV's sensor frame such as
#   cav_641/lidar, or the ego's frame for fused maps); header.stamp: the LiDAR sweep time.

std_msgs/Header header
string cav_id                       # producing CAV ("fused" for the ego's fused map)
geometry_msgs/Pose sensor_pose      # pose of header.frame_id in the world frame "map" (m, quaternion)
GridSpec grid                       # raster used for cell_index / cell_evidence
EvidenceLayer road
EvidenceLayer object
float32 processing_time             # s, wall time from cloud arrival to this map

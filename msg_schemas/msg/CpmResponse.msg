# Collective perception response of a cooperative CAV to one CpmRequest.
# Evidence is given for the request's cells (request grid, ego frame) where the sender has
# evidence (u_coop < threshold). Proposals and keypoints are in the SENDER's frame
# (header.frame_id, e.g. cav_650/lidar); the ego transforms them with sender_pose.

std_msgs/Header header              # stamp: the sender's LiDAR frame time
string sender_id
string ego_id                       # recipient (the requesting ego)
uint32 request_seq                  # CpmRequest.seq answered
geometry_msgs/Pose sender_pose      # pose of header.frame_id in the world frame "map"
float32 u_coop                      # sender's uncertainty threshold used for the answer
CellEvidence road
CellEvidence object

# Stage-one proposals (boxes, sender frame)
float32[] proposal_centers          # [P * 3] m
float32[] proposal_sizes            # [P * 3] m, length (x), width (y), height (z)
float32[] proposal_yaws             # [P] rad, about +z
float32[] proposal_scores           # [P] IoU-rectified scores, 0..1

# Keypoints inside the proposals, for stage-two refinement at the ego (only when the request
# asked for stage two). KEYPOINTS_FLOAT32: the two float32 arrays; KEYPOINTS_COMPACT:
# keypoint_packed (gevbev_core/cpm/keypoint_encoding.py: int16 cm coordinates, 8-bit
# features over per-channel ranges, zlib) and empty float32 arrays.
uint8 KEYPOINTS_FLOAT32 = 0
uint8 KEYPOINTS_COMPACT = 1
uint16 keypoint_feature_dim         # C
uint8 keypoint_encoding             # KEYPOINTS_*
float32[] keypoint_xyz              # [Q * 3] m, sender frame
float32[] keypoint_features         # [Q * C] learned features
uint8[] keypoint_packed             # COMPACT payload

# Left out to fit the request's byte_budget (most certain cells first; keypoints only when
# every cell fits): the keypoints, and requested cells with evidence not sent, per layer.
bool keypoints_omitted
uint32 road_omitted
uint32 object_omitted

# Trust (docs/security.md): keep it the LAST field; new fields go above it.
SecurityBlock security              # signature over the CDR bytes of every field above

# Collective perception request: the ego asks for evidence where its own uncertainty is high.
# header.frame_id: the ego's sensor frame the grid is expressed in; header.stamp: the frame's
# LiDAR time. The requested cells are a bitmask over grid, one per layer.

uint8 STRATEGY_ALL = 0    # CPM_all: cared area = the whole field of view (the grid)
uint8 STRATEGY_ROAD = 1   # CPM_road: cared area = road cells of the HD map

uint8 MASK_PACKED = 0     # mask = numpy.packbits(bits, bitorder="little"), ceil(W*H/8) bytes
uint8 MASK_ZLIB = 1       # mask = zlib.compress(MASK_PACKED bytes)

std_msgs/Header header
string ego_id
uint32 seq                          # request sequence number, echoed by responses
geometry_msgs/Pose ego_pose         # pose of header.frame_id in the world frame "map"
GridSpec grid
float32 u_threshold                 # requested where u_ego >= u_threshold (dimensionless, 0..1)
uint8 strategy                      # STRATEGY_ALL or STRATEGY_ROAD
uint8 mask_encoding                 # MASK_PACKED or MASK_ZLIB
uint32 road_count                   # number of requested road-layer cells
uint8[] road_mask                   # requested cells of the road layer
uint32 object_count                 # number of requested object-layer cells
uint8[] object_mask                 # requested cells of the object layer
builtin_interfaces/Time deadline    # responses arriving later are not fused
string[] recipients                 # CAV ids asked to answer; empty = every CAV in range
bool stage_two                      # also answer with proposals and keypoints (stage two);
                                    # the ego asks for them once per frame (primary mode)
uint32 byte_budget                  # wire bytes a response should have at most (0: unlimited):
                                    # the ego's estimate of what the link delivers before the
                                    # deadline; the CAV sends its most certain cells first

# Trust (docs/security.md): keep it the LAST field; new fields go above it.
SecurityBlock security              # signature over the CDR bytes of every field above

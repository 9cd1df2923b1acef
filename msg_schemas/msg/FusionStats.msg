# Per-frame statistics of the ego fusion node for one CPM request mode.
# header.stamp: the ego's LiDAR frame time; header.frame_id: the ego's sensor frame.

std_msgs/Header header
string ego_id
uint32 request_seq
string mode                      # "cpm_all", "cpm_road" or "share_all"
uint8 strategy                   # CpmRequest.STRATEGY_*
float32 u_threshold
uint32 road_requested            # requested cells per layer
uint32 object_requested
string[] senders                 # cooperative CAVs whose response was fused
uint32[] response_bytes          # [len(senders)] exact received bytes of each response
uint32[] road_bytes              # [len(senders)] bytes of its road CellEvidence
uint32[] object_bytes            # [len(senders)] bytes of its object CellEvidence
uint32[] road_cells              # [len(senders)] answered cells per layer
uint32[] object_cells
uint32[] stage_two_bytes         # [len(senders)] bytes of its proposals + keypoints (meter rule)
uint32 keypoints_used            # keypoints (all CAVs, ego included) the refinement read
uint32 boxes_refined             # fused boxes stage two refined (0: no stage two / no keypoints)
uint32 responses_late            # arrived after the deadline (not fused)
uint32 responses_invalid         # undecodable / not matching the request (not fused)
string[] missing                 # expected CAVs that did not answer
float32 latency_ms               # request published -> fused map published (the node clock)
uint32 byte_budget               # bytes per response the request asked for at most (0: unlimited)
uint32[] cells_omitted           # [len(senders)] cells with evidence left out for the budget
uint32[] security_bytes          # [len(senders)] bytes of its SecurityBlock (signature overhead)
uint32 responses_rejected        # refused by the trust checks so far (cumulative): signature,
                                 # replay, rate, plausibility (docs/security.md)

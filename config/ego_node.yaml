# Parameters of ego_node (gevbev_ros/node_params.py, EgoNodeParams).
# ros2 run gevbev_ros ego_node --ros-args --params-file config/ego_node.yaml -p ego_id:=641
/**:
  ros__parameters:
    ego_id: ""                 # required
    cavs: [""]                 # cooperative CAV ids expected to answer (for "missing")
    modes: ["cpm_all", "cpm_road", "share_all"]   # the first is published as the fused map
    u_ego: 0.5                 # request cells where the ego's u >= u_ego
    deadline_ms: 50.0          # responses later than this after the request are dropped
    grid_extent: 50.0
    grid_resolution: 0.4
    summary_period: 5.0
    input_timeout: 10.0        # s: /diagnostics ERROR when no own map came for this long
    checkpoint: ""             # whose stage-two RoI head refines the fused boxes; "": shipped
    stage_two: true            # ask the primary mode for keypoints and refine the fused boxes
    cpm_reliability: "reliable"  # CPM QoS: reliable | best_effort (lifespan = deadline_ms)
    adaptive_budget: false     # ask each CAV for at most what the link delivered by the deadline
    link_rate_mbit: 0.0        # nominal radio rate: the first adaptive budget (0: unlimited)
    ego_length: 4.41           # m, the ego's own car (dropped from the fused boxes)
    ego_width: 1.98            # m
    ego_offset_x: 0.0          # m, its centre ahead of the LiDAR
    security: "off"            # CPM signatures: off | sign | enforce (docs/security.md)
    keys_dir: ""               # key store of gevbev keys init / issue (unless off)

# Parameters of cav_node (gevbev_ros/node_params.py, CavNodeParams: descriptions and ranges).
# ros2 run gevbev_ros cav_node --ros-args --params-file config/cav_node.yaml -p cav_id:=641
/**:
  ros__parameters:
    cav_id: ""                 # required: its frame is cav_<id>/lidar
    checkpoint: ""             # empty: the shipped weights gevbev_core/weights/gevbev.pt
    device: "cpu"              # or "cuda"
    threads: 1                 # torch CPU threads (2 were slower on a 2-core VM: platform-notes)
    head_precision: "fp32"     # fp32 | bf16 (heads' dense convs; bf16 needs a CPU with bf16)
    grid_extent: 50.0          # m, half size of the map's raster grid
    grid_resolution: 0.4       # m
    intensity_scale: 0.0       # 0: uint8 / 255, uint16 / 65535, float as is; > 0: that factor
    u_coop: 1.0                # answer requested cells where u < u_coop (paper: 1.0)
    cpm_encoding: "compact"    # compact | float32
    keypoint_encoding: "compact"   # stage-two keypoints: compact | float32
    keep_frames: 10            # recent predictions kept to answer requests
    max_points: 2000000        # clouds with more points are refused (memory bound)
    max_keypoints: 0           # stage-two keypoints shared per frame at most; 0: the model's cap
    publish_cells: true        # observed-cell raster in the EvidentialMap
    cpm_reliability: "reliable"  # CPM QoS: reliable | best_effort
    cpm_lifespan_ms: 0.0       # responses' lifespan (the ego's deadline); 0: unlimited
    publish_viewer_layers: true
    summary_period: 5.0        # s
    input_timeout: 10.0        # s: /diagnostics ERROR when no cloud came for this long
    security: "off"            # CPM signatures: off | sign | enforce (docs/security.md)
    keys_dir: ""               # key store of gevbev keys init / issue (unless off)

"""ROS 2 nodes: thin wrappers over gevbev_core (one main() per executable)."""

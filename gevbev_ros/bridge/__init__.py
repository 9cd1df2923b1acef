"""Bridge: ROS messages <-> gevbev_core arrays and dataclasses (no Node here)."""

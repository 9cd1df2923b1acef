"""GevBEV ROS 2 layer: bridge, nodes, bag conversion and the demo."""

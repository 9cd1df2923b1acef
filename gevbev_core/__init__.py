"""GevBEV core: pure numpy/torch, never imports ROS or bag packages."""

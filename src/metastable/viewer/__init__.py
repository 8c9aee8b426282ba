"""The biped as ROS viewers show it: its URDF, TF and markers from the model (pure arrays), and
recordings drawn headless from those same viewer topics."""

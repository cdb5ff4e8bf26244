"""ROS-free analysis: the sim-versus-real mismatch analyser."""

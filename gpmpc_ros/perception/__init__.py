"""ROS-free perception: image buffers to arrays, AprilTag detection, normalised features, rendering."""

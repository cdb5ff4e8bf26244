"""Reading and writing ROS bags (rosbags) and configuration files."""

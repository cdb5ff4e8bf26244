"""gpmpc_ros: Gaussian-process cautious MPC for visual servoing of a mobile robot.

The algorithms live in ROS-free subpackages (`core`, `perception`, `analysis`, `io`); `nodes`
holds the thin rclpy shells and `commands` the `gpmpc` command line.
"""

__version__ = '0.1.0'

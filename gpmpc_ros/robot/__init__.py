"""What the nodes do, without ROS: the controller's safety rules (`servo`), the gyro's heading
(`heading`) and the simulated robot (`sim`). The nodes and `gpmpc replay` drive these classes."""

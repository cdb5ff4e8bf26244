"""ROS-free algorithms: camera model, nominal model, plant, GP, ADM, costs, iLQR, controller."""

"""ROS 2 nodes of lb_consensus: thin layers that turn messages into arrays and call the core."""

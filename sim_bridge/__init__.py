"""Simulated robots for csil_ros; ``sim_bridge.tasks`` holds the ROS-free MuJoCo task envs."""

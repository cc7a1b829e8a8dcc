"""The rclpy nodes of the suite: policy, replay, learner (README.md beside this file)."""

"""The CSIL algorithm core: pure PyTorch, no ROS imports (a test enforces it)."""

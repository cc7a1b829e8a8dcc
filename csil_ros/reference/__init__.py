"""The single-process reference loop: CSIL, BC and SQIL on a MuJoCo task without ROS."""

"""Demonstration import from rosbags through an interface contract (csil_ros.contract)."""

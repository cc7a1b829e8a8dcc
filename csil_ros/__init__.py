"""csil_ros: online finetuning of deployed behavioural-cloning policies with CSIL on ROS 2."""

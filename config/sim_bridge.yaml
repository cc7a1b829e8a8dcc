# Parameters of the MuJoCo bridge node (sim_bridge/node.py), in the ROS 2 parameters file format:
#   ros2 run csil_ros sim_bridge --ros-args --params-file config/sim_bridge.yaml
# Values given after it with -p name:=value win. The node is named sim_bridge; under a namespace
# (ros2 run ... --ros-args -r __ns:=/robot) the key must be /robot/sim_bridge.
# Read-only parameters are fixed when the node starts.
sim_bridge:
  ros__parameters:
    # Task to simulate: reach (default), push, reach_narrow, reach_mid, hopper, halfcheetah,
    # walker2d or ant (sim_bridge/tasks/README.md). Read-only. Default: reach.
    task: reach
    # 'realtime': a timer steps at the control rate with a zero-order hold of the last command
    # and counts late or missing commands; 'lockstep': one control step per received command,
    # stamps in simulated time. Read-only. Default: realtime.
    mode: realtime
    # Seed of the first episode's reset (integer, 0 .. 2^31-1); later episodes continue its
    # generator. Read-only. Default: 0.
    seed: 0
    # Realtime tick rate in Hz (0 .. 1000). 0 means the task's own control rate (push: 20 Hz),
    # at which simulated time keeps pace with the wall clock. Lockstep ignores it.
    # Read-only. Default: 0.0.
    control_rate_hz: 0.0
    # Lockstep only: seconds between republications of an episode's first observation while
    # no command has arrived yet, so that late subscribers can start (0.05 .. 60 s).
    # Read-only. Default: 1.0.
    republish_period_s: 1.0
    # Seconds between /diagnostics statuses (0.1 .. 60 s). Read-only. Default: 1.0.
    diagnostics_period_s: 1.0
    # Seconds between repeated warnings of one kind (refused or clamped commands), 0 .. 3600 s;
    # can be changed while the node runs (ros2 param set). Default: 5.0.
    warn_throttle_s: 5.0

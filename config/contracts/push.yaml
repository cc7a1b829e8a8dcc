# Interface contract of the task 'push' (sim_bridge/tasks/push.py): the topics the MuJoCo
# bridge publishes, turned into the task's 16-d observation and 3-d action.
# Format reference: config/contracts/README.md.
format: csil_ros.contract/1
name: push
control_rate_hz: 20.0
alignment:
  # Each command is one control step; every other topic is read as it was at the command's time.
  rule: hold
  # Receive (bag) time: the command topic has no header, and one time base avoids mixing clocks.
  stamps: receive
observation:
  # [0:3] joint angles (rad), in this order whatever order the JointState lists them in.
  - name: joint_position
    topic: joint_states
    type: sensor_msgs/msg/JointState
    joints: [shoulder_joint, elbow_joint, wrist_joint]
    field: position
  # [3:6] joint velocities (rad/s).
  - name: joint_velocity
    topic: joint_states
    type: sensor_msgs/msg/JointState
    joints: [shoulder_joint, elbow_joint, wrist_joint]
    field: velocity
  # [6:8] fingertip xy (m): no topic carries it; the task's forward kinematics computes it
  # (registered by setup.py as the derived feature push.fingertip_xy).
  - name: fingertip
    function: push.fingertip_xy
    inputs: [joint_position]
    size: 2
  # [8:10] puck centre xy (m).
  - name: puck
    topic: puck_pose
    type: geometry_msgs/msg/PoseStamped
    fields: [pose.position.x, pose.position.y]
  # [10:12] goal centre xy (m).
  - name: goal
    topic: goal_point
    type: geometry_msgs/msg/PointStamped
    fields: [point.x, point.y]
  # [12:14] puck xy - fingertip xy.
  - name: puck_from_fingertip
    difference: [puck, fingertip]
  # [14:16] goal xy - puck xy.
  - name: goal_from_puck
    difference: [goal, puck]
action:
  # Joint velocity commands (rad/s) for shoulder, elbow, wrist; [-2, 2] maps to [-1, 1].
  topic: command
  type: std_msgs/msg/Float64MultiArray
  field: data[0:3]
  low: [-2.0, -2.0, -2.0]
  high: [2.0, 2.0, 2.0]
episodes:
  # std_msgs/String with JSON such as {"event": "end", "episode": 3, "terminated": false, ...};
  # an episode is terminal only when its end event says "terminated": true.
  mode: event
  topic: episode_event
  type: std_msgs/msg/String

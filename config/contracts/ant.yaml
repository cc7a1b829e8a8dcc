# Interface contract of the Gymnasium task 'ant' (Ant-v5 without contact forces,
# sim_bridge/tasks/locomotion.py): the topics the MuJoCo bridge publishes, turned into the env's
# 27-d observation and 8-d action.
# Format reference: config/contracts/README.md (section "Locomotion contracts").
format: csil_ros.contract/1
name: ant
control_rate_hz: 20.0  # 1 / env.dt: 5 physics steps of 10 ms
alignment:
  # Each command is one control step; every other topic is read as it was at the command's time.
  rule: hold
  # Receive (bag) time: the command topic has no header, and one time base avoids mixing clocks.
  stamps: receive
observation:
  # [0:1] torso height (m): the free joint's z; Gymnasium drops x and y.
  - name: torso_height
    topic: base_pose
    type: geometry_msgs/msg/PoseStamped
    field: pose.position.z
  # [1:5] torso orientation, the free joint's quaternion in MuJoCo's order w, x, y, z (the
  # message's order is x, y, z, w).
  - name: torso_orientation
    topic: base_pose
    type: geometry_msgs/msg/PoseStamped
    fields: [pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z]
  # [5:13] hip and ankle angles (rad) in the model's joint order (legs 1 to 4), not the
  # actuator order (leg 4 first) that JointState lists them in.
  - name: joint_position
    topic: joint_states
    type: sensor_msgs/msg/JointState
    joints: [hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3, hip_4, ankle_4]
    field: position
  # [13:19] the free joint's velocity: linear (m/s, world frame), then angular (rad/s, torso
  # frame), as MuJoCo's qvel and the bridge's base_twist hold it.
  - name: torso_velocity
    topic: base_twist
    type: geometry_msgs/msg/TwistStamped
    fields: [twist.linear, twist.angular]
  # [19:27] joint velocities (rad/s), model order.
  - name: joint_velocity
    topic: joint_states
    type: sensor_msgs/msg/JointState
    joints: [hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3, hip_4, ankle_4]
    field: velocity
action:
  # Actuator controls in actuator order (hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2, hip_3,
  # ankle_3), the env's ctrlrange [-1, 1] (the motors' gear 150 turns them into N m); mapped to
  # the policy's [-1, 1].
  topic: command
  type: std_msgs/msg/Float64MultiArray
  field: data[0:8]
  low: [-1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0]
  high: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
episodes:
  # std_msgs/String with JSON such as {"event": "end", "episode": 3, "terminated": true, ...}:
  # terminated when the torso leaves the healthy height range, truncated at 1000 steps.
  mode: event
  topic: episode_event
  type: std_msgs/msg/String

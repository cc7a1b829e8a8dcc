# Example interface contract for a teleoperated 2-joint arm with an IMU and a tracked object.
# It shows most of the format (reference: config/contracts/README.md); adapt names and topics.
format: csil_ros.contract/1
name: example_arm
control_rate_hz: 50.0
alignment:
  rule: hold          # default for every observation topic
  tolerance_s: 0.02   # used by 'nearest' and 'drop'
  stamps: header      # sensors stamp their messages; topics without a header say 'receive'
observation:
  # Joint angles and velocities by name, in this order, whatever order the driver publishes.
  - name: arm
    topic: /arm/joint_states
    type: sensor_msgs/msg/JointState
    joints: [shoulder, elbow]
    fields: [position, velocity]
  # A Vector3 expands to x, y, z; scale converts m/s^2 to units of g.
  - name: acceleration
    topic: /imu/data
    type: sensor_msgs/msg/Imu
    field: linear_acceleration
    scale: 0.10197
    rule: nearest     # 400 Hz IMU: the closest sample within 20 ms, else the step is dropped
  # Two fields of a pose; an index or a slice picks array elements (e.g. covariance[0:3]).
  - name: object
    topic: /tracker/object_pose
    type: geometry_msgs/msg/PoseStamped
    fields: [pose.position.x, pose.position.y]
    rule: drop        # use the last pose only while it is at most 20 ms old
  # The tool point as the arm driver reports it.
  - name: tool
    topic: /arm/tool_point
    type: geometry_msgs/msg/PointStamped
    fields: [point.x, point.y]
  # Computed from two features listed before it (same size): object xy - tool xy.
  - name: object_from_tool
    difference: [object, tool]
action:
  # Joint velocity commands by name; [-1.5, 1.5] rad/s maps to [-1, 1].
  topic: /arm/velocity_command
  type: sensor_msgs/msg/JointState
  joints: [shoulder, elbow]
  field: velocity
  stamps: receive
  low: [-1.5, -1.5]
  high: [1.5, 1.5]
episodes:
  # The teleoperation UI publishes true while a demonstration is being recorded.
  mode: flag
  topic: /teleop/recording
  type: std_msgs/msg/Bool
  field: data
  min_steps: 10

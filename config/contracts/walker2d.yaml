# Interface contract of the Gymnasium task 'walker2d' (Walker2d-v5,
# sim_bridge/tasks/locomotion.py): the topics the MuJoCo bridge publishes, turned into the env's
# 17-d observation and 6-d action.
# Format reference: config/contracts/README.md (section "Locomotion contracts").
format: csil_ros.contract/1
name: walker2d
control_rate_hz: 125.0  # 1 / env.dt: 4 physics steps of 2 ms
alignment:
  # Each command is one control step; every other topic is read as it was at the command's time.
  rule: hold
  # Receive (bag) time: the command topic has no header, and one time base avoids mixing clocks.
  stamps: receive
observation:
  # [0:8] qpos without rootx (Gymnasium drops the forward position): torso height rootz (m),
  # torso pitch rooty (rad), then the joint angles (rad) in the model's joint order (right leg,
  # then left leg).
  - name: position
    topic: joint_states
    type: sensor_msgs/msg/JointState
    joints: [rootz, rooty, thigh_joint, leg_joint, foot_joint, thigh_left_joint, leg_left_joint,
             foot_left_joint]
    field: position
  # [8:17] qvel: rootx, rootz (m/s), rooty and the joints (rad/s), clipped to +-10 as Gymnasium
  # clips them.
  - name: velocity
    topic: joint_states
    type: sensor_msgs/msg/JointState
    joints: [rootx, rootz, rooty, thigh_joint, leg_joint, foot_joint, thigh_left_joint,
             leg_left_joint, foot_left_joint]
    field: velocity
    clip: [-10.0, 10.0]
action:
  # Actuator controls in actuator order (right thigh, leg, foot, then left), the env's ctrlrange
  # [-1, 1] (the motors' gear 100 turns them into N m); mapped to the policy's [-1, 1].
  topic: command
  type: std_msgs/msg/Float64MultiArray
  field: data[0:6]
  low: [-1.0, -1.0, -1.0, -1.0, -1.0, -1.0]
  high: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
episodes:
  # std_msgs/String with JSON such as {"event": "end", "episode": 3, "terminated": true, ...}:
  # terminated when the walker falls (unhealthy), truncated at 1000 steps.
  mode: event
  topic: episode_event
  type: std_msgs/msg/String

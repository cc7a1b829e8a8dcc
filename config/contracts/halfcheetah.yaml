# Interface contract of the Gymnasium task 'halfcheetah' (HalfCheetah-v5,
# sim_bridge/tasks/locomotion.py): the topics the MuJoCo bridge publishes, turned into the env's
# 17-d observation and 6-d action.
# Format reference: config/contracts/README.md (section "Locomotion contracts").
format: csil_ros.contract/1
name: halfcheetah
control_rate_hz: 20.0  # 1 / env.dt: 5 physics steps of 10 ms
alignment:
  # Each command is one control step; every other topic is read as it was at the command's time.
  rule: hold
  # Receive (bag) time: the command topic has no header, and one time base avoids mixing clocks.
  stamps: receive
observation:
  # [0:8] qpos without rootx (Gymnasium drops the forward position): torso height rootz (m),
  # torso pitch rooty (rad, not wrapped: a pose message could not give it), then the joint
  # angles (rad) in the model's joint order (back leg, then front leg).
  - name: position
    topic: joint_states
    type: sensor_msgs/msg/JointState
    joints: [rootz, rooty, bthigh, bshin, bfoot, fthigh, fshin, ffoot]
    field: position
  # [8:17] qvel: rootx, rootz (m/s), rooty and the joints (rad/s); HalfCheetah does not clip.
  - name: velocity
    topic: joint_states
    type: sensor_msgs/msg/JointState
    joints: [rootx, rootz, rooty, bthigh, bshin, bfoot, fthigh, fshin, ffoot]
    field: velocity
action:
  # Actuator controls in actuator order (bthigh, bshin, bfoot, fthigh, fshin, ffoot), the env's
  # ctrlrange [-1, 1] (gears 120 / 90 / 60 / 120 / 60 / 30 turn them into N m); mapped to the
  # policy's [-1, 1].
  topic: command
  type: std_msgs/msg/Float64MultiArray
  field: data[0:6]
  low: [-1.0, -1.0, -1.0, -1.0, -1.0, -1.0]
  high: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
episodes:
  # std_msgs/String with JSON such as {"event": "end", "episode": 3, "truncated": true, ...}:
  # HalfCheetah never terminates; every episode is truncated at 1000 steps.
  mode: event
  topic: episode_event
  type: std_msgs/msg/String

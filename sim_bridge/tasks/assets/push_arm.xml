<!--
  Planar 3-link arm pushing a puck on a table: the 'push' task of sim_bridge.tasks.push.

  Only the fingertip and the puck collide; the links ride above the puck. Table friction is
  modelled as viscous damping on the puck's slide-slide-hinge joints: it is isotropic (dry
  frictionloss on two slide joints is not) and needs no puck-table contacts, which keeps a
  control step cheap. Link lengths must match LINK_LENGTHS in push.py (a test checks it).
-->
<mujoco model="push_arm">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" gravity="0 0 -9.81"/>

  <default>
    <geom contype="0" conaffinity="0" density="600" rgba="0.75 0.75 0.8 1"/>
    <joint armature="0.005" damping="0.05"/>
    <default class="contact">
      <geom contype="1" conaffinity="1" condim="3" friction="0.4 0.005 0.0001" solref="0.01 1"/>
    </default>
  </default>

  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.32 0.3 0.28" rgb2="0.38 0.36 0.34"
             width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="8 8"/>
  </asset>

  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1"/>
    <camera name="top" pos="0.3 0 1.1" xyaxes="0 -1 0 1 0 0"/>
    <geom name="table" type="plane" size="0.7 0.7 0.01" material="table"/>
    <geom name="base" type="cylinder" size="0.04 0.04" pos="0 0 0.04" rgba="0.3 0.3 0.35 1"/>
    <site name="goal" type="cylinder" size="0.03 0.001" pos="0.4 0 0.001"
          rgba="0.2 0.8 0.2 0.5"/>

    <body name="link1" pos="0 0 0.09">
      <joint name="shoulder_joint" type="hinge" axis="0 0 1" range="-3.0 3.0"/>
      <geom type="capsule" fromto="0 0 0 0.22 0 0" size="0.02"/>
      <body name="link2" pos="0.22 0 0">
        <joint name="elbow_joint" type="hinge" axis="0 0 1" range="-2.7 2.7"/>
        <geom type="capsule" fromto="0 0 0 0.2 0 0" size="0.018"/>
        <body name="link3" pos="0.2 0 0">
          <joint name="wrist_joint" type="hinge" axis="0 0 1" range="-2.7 2.7"/>
          <geom type="capsule" fromto="0 0 0 0.15 0 0" size="0.015"/>
          <geom name="fingertip" class="contact" type="cylinder" size="0.012 0.035"
                pos="0.15 0 -0.04" rgba="0.9 0.5 0.1 1"/>
          <site name="ee" pos="0.15 0 -0.06" size="0.005"/>
        </body>
      </body>
    </body>

    <body name="puck" pos="0 0 0.02">
      <joint name="puck_x" type="slide" axis="1 0 0" damping="1.5" armature="0"/>
      <joint name="puck_y" type="slide" axis="0 1 0" damping="1.5" armature="0"/>
      <joint name="puck_yaw" type="hinge" axis="0 0 1" damping="0.002" armature="0"/>
      <geom name="puck" class="contact" type="cylinder" size="0.035 0.02" mass="0.15"
            rgba="0.2 0.4 0.9 1"/>
    </body>
  </worldbody>

  <actuator>
    <velocity name="shoulder_vel" joint="shoulder_joint" kv="6" ctrlrange="-2 2"
              forcerange="-8 8"/>
    <velocity name="elbow_vel" joint="elbow_joint" kv="4" ctrlrange="-2 2" forcerange="-6 6"/>
    <velocity name="wrist_vel" joint="wrist_joint" kv="2" ctrlrange="-2 2" forcerange="-4 4"/>
  </actuator>
</mujoco>

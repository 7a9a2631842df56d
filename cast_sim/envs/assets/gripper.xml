<!--
  cast-sim's built-in robot: a floating parallel-jaw gripper.

  The model's world frame is the mount (cast_sim.envs.robot): origin on the floor beside
  the scene, +x towards the scene centre, +z up. The hand slides along x, y, z and turns
  about z (yaw) relative to the mount; both fingers slide symmetrically (an equality
  couples them) and one position actuator drives the half-opening (0 closed, 0.05 open,
  so the jaws open to 10 cm). Every actuator is a position servo: the action is a target.

  The hand frame's origin is the pinch point between the finger pads (site "pinch"),
  so the z target is the height of the pinch point above the floor. Moving bodies are
  gravity-compensated (a servo does not sag); held objects still weigh on the z servo.
-->
<mujoco model="cast_sim_gripper">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="gripper">
      <joint armature="0.01" damping="1"/>
      <geom type="box" density="0" condim="3" friction="1 0.005 0.0001" rgba="0.28 0.3 0.34 1"/>
      <default class="pad">
        <geom condim="4" friction="1.5 0.02 0.0001" solref="0.004 1" solimp="0.95 0.99 0.001"
              rgba="0.08 0.08 0.08 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="hand" childclass="gripper" gravcomp="1">
      <joint name="x" type="slide" axis="1 0 0" range="-0.1 1.0"/>
      <joint name="y" type="slide" axis="0 1 0" range="-0.6 0.6"/>
      <joint name="z" type="slide" axis="0 0 1" range="0 0.6"/>
      <joint name="yaw" type="hinge" axis="0 0 1" range="-3.1416 3.1416" damping="0.05"/>
      <inertial pos="0 0 0.13" mass="0.6" diaginertia="0.004 0.004 0.003"/>
      <site name="pinch" pos="0 0 0" size="0.006" rgba="0.9 0.2 0.2 1" group="4"/>
      <geom name="palm" size="0.025 0.07 0.015" pos="0 0 0.125"/>
      <geom name="wrist" type="cylinder" size="0.018 0.04" pos="0 0 0.18"/>
      <body name="left_finger" gravcomp="1">
        <joint name="left" type="slide" axis="0 1 0" range="0 0.05"/>
        <inertial pos="0 0.012 0.06" mass="0.05" diaginertia="1e-4 1e-4 1e-5"/>
        <geom name="left_link" size="0.01 0.004 0.045" pos="0 0.012 0.065"/>
        <geom name="left_pad" class="pad" size="0.013 0.004 0.022" pos="0 0.004 0"/>
      </body>
      <body name="right_finger" gravcomp="1">
        <joint name="right" type="slide" axis="0 -1 0" range="0 0.05"/>
        <inertial pos="0 -0.012 0.06" mass="0.05" diaginertia="1e-4 1e-4 1e-5"/>
        <geom name="right_link" size="0.01 0.004 0.045" pos="0 -0.012 0.065"/>
        <geom name="right_pad" class="pad" size="0.013 0.004 0.022" pos="0 -0.004 0"/>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="left_finger" body2="right_finger"/>
  </contact>

  <equality>
    <joint joint1="right" joint2="left" polycoef="0 1 0 0 0" solref="0.005 1"/>
  </equality>

  <actuator>
    <position name="x" joint="x" kp="1500" kv="80" ctrlrange="-0.1 1.0" forcerange="-60 60"/>
    <position name="y" joint="y" kp="1500" kv="80" ctrlrange="-0.6 0.6" forcerange="-60 60"/>
    <position name="z" joint="z" kp="1500" kv="80" ctrlrange="0 0.6" forcerange="-60 60"/>
    <position name="yaw" joint="yaw" kp="20" kv="1" ctrlrange="-3.1416 3.1416" forcerange="-5 5"/>
    <position name="grip" joint="left" kp="400" kv="8" ctrlrange="0 0.05" forcerange="-20 20"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0 0 0.3 0 0.05 0.05" ctrl="0 0 0.3 0 0.05"/>
  </keyframe>
</mujoco>

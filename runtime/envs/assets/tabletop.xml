<!-- Tabletop scene shared by every qvla task suite.
     Frame: x to the right as seen from the front camera, y away from it, z up; the table top is z=0.
     The gripper is a mocap body (kinematic, no collision): the env moves it; a grasp is a weld
     equality constraint between the gripper and one cube, switched on/off by the grip command.
     Cube colours, and the plate/bin positions (static bodies), are set per episode by the env;
     cubes a suite does not use are parked off the table, out of every camera's view. -->
<mujoco model="qvla_tabletop">
  <compiler angle="radian"/>
  <option timestep="0.005" integrator="implicitfast"/>
  <visual>
    <global offwidth="256" offheight="256"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="flat" rgb1="0.82 0.85 0.9" rgb2="0.82 0.85 0.9" width="16" height="16"/>
  </asset>
  <default>
    <geom friction="1.0 0.01 0.001" solref="0.01 1" condim="3"/>
    <default class="cube">
      <geom type="box" size="0.03 0.03 0.03" mass="0.1"/>
    </default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1" mass="0"/>
    </default>
    <default class="wall">
      <geom type="box" rgba="0.55 0.35 0.2 1"/>
    </default>
  </default>
  <worldbody>
    <light name="sun" directional="true" pos="0 -0.3 1.5" dir="0 0.3 -1" diffuse="0.5 0.5 0.5" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 -0.05" size="3 3 0.1" rgba="0.35 0.35 0.38 1"/>
    <geom name="table" type="box" pos="0 0 -0.025" size="0.36 0.24 0.025" rgba="0.55 0.5 0.45 1"/>
    <camera name="front" pos="0 -0.62 0.62" xyaxes="1 0 0 0 0.707 0.707" fovy="40"/>

    <body name="gripper" mocap="true" pos="0 -0.05 0.25">
      <geom name="palm" class="visual" type="box" pos="0 0 0.05" size="0.045 0.015 0.012" rgba="0.2 0.2 0.2 1"/>
      <geom name="stem" class="visual" type="cylinder" pos="0 0 0.09" size="0.01 0.03" rgba="0.3 0.3 0.3 1"/>
      <geom name="finger_left" class="visual" type="box" pos="-0.04 0 0.015" size="0.006 0.012 0.03" rgba="0.1 0.1 0.1 1"/>
      <geom name="finger_right" class="visual" type="box" pos="0.04 0 0.015" size="0.006 0.012 0.03" rgba="0.1 0.1 0.1 1"/>
      <site name="grasp" pos="0 0 0" size="0.005" rgba="0 0 0 0"/>
      <camera name="wrist" pos="0 -0.07 0.09" xyaxes="1 0 0 0 0.84 0.54" fovy="75"/>
    </body>

    <body name="plate" pos="0 0 0">
      <geom name="plate" type="cylinder" pos="0 0 0.008" size="0.08 0.008" rgba="0.95 0.95 0.95 1"/>
    </body>

    <body name="bin" pos="0.2 0.1 0">
      <geom name="bin_floor" class="wall" pos="0 0 0.004" size="0.085 0.085 0.004"/>
      <geom name="bin_wall_l" class="wall" pos="-0.08 0 0.035" size="0.005 0.085 0.035"/>
      <geom name="bin_wall_r" class="wall" pos="0.08 0 0.035" size="0.005 0.085 0.035"/>
      <geom name="bin_wall_f" class="wall" pos="0 -0.08 0.035" size="0.085 0.005 0.035"/>
      <geom name="bin_wall_b" class="wall" pos="0 0.08 0.035" size="0.085 0.005 0.035"/>
    </body>

    <body name="cube0" pos="1.0 1.0 0.03"><freejoint name="cube0"/><geom name="cube0" class="cube" rgba="0.85 0.1 0.1 1"/></body>
    <body name="cube1" pos="1.2 1.0 0.03"><freejoint name="cube1"/><geom name="cube1" class="cube" rgba="0.1 0.7 0.15 1"/></body>
    <body name="cube2" pos="1.4 1.0 0.03"><freejoint name="cube2"/><geom name="cube2" class="cube" rgba="0.1 0.25 0.9 1"/></body>
    <body name="cube3" pos="1.6 1.0 0.03"><freejoint name="cube3"/><geom name="cube3" class="cube" rgba="0.95 0.85 0.1 1"/></body>
  </worldbody>
  <equality>
    <weld name="hold0" body1="gripper" body2="cube0" active="false" solref="0.01 1"/>
    <weld name="hold1" body1="gripper" body2="cube1" active="false" solref="0.01 1"/>
    <weld name="hold2" body1="gripper" body2="cube2" active="false" solref="0.01 1"/>
    <weld name="hold3" body1="gripper" body2="cube3" active="false" solref="0.01 1"/>
  </equality>
</mujoco>

<!--
  DepthCache tabletop scene: a Cartesian gripper with a visible forearm, three 4 cm cubes, a bin.

  World frame: origin at the centre of the table top, z up, +x towards the third-person camera.
  Only primitive geoms that mjx.ray can hit (plane, box, capsule, sphere): cylinders are invisible
  to it. Geoms are kept few because ray-casting cost is about linear in their number.

  Contact filtering (contype/conaffinity bits): 1 = static scenery (table, bin walls),
  2 = objects (cubes), 4 = gripper (palm, fingers). Cubes collide with everything; scenery and the
  gripper never collide with each other or with themselves; the floor, back wall and forearm are
  visual only.
-->
<mujoco model="depthcache_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" iterations="6" ls_iterations="6" solver="Newton" cone="pyramidal"
          integrator="Euler">
    <flag warmstart="enable"/>
  </option>

  <custom>
    <!-- MJX keeps only the 32 deepest contacts (of 108 candidates): 4x fewer constraint rows; three
         resting cubes plus a grasp need about 20. -->
    <numeric name="max_contact_points" data="32"/>
  </custom>

  <visual>
    <global offwidth="640" offheight="640"/>
  </visual>

  <asset>
    <!-- mjx.ray crashes on a model without any material; this one is unused. -->
    <material name="dummy" rgba="1 1 1 1"/>
  </asset>

  <default>
    <geom contype="0" conaffinity="0" condim="3" friction="1 0.005 0.0001" solref="0.01 1"/>
    <default class="scenery">
      <geom contype="1" conaffinity="0"/>
    </default>
    <default class="cube">
      <geom type="box" size="0.02 0.02 0.02" contype="2" conaffinity="7" mass="0.05"
            friction="1.2 0.005 0.0001"/>
    </default>
    <default class="gripper">
      <geom contype="4" conaffinity="0" friction="1.5 0.005 0.0001"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" directional="true" pos="0.6 0.3 2.0" dir="-0.35 -0.2 -1" diffuse="0.8 0.8 0.8"/>

    <!-- Far background: floor 0.75 m below the table top and a wall 2.5 m behind the table. -->
    <geom name="floor" type="plane" pos="0 0 -0.75" size="0 0 1" rgba="0.45 0.42 0.38 1"/>
    <geom name="back_wall" type="plane" pos="-2.5 0 0" zaxis="1 0 0" size="0 0 1"
          rgba="0.72 0.74 0.78 1"/>

    <geom name="table" class="scenery" type="box" pos="0 0 -0.025" size="0.35 0.5 0.025"
          rgba="0.55 0.38 0.24 1"/>

    <!-- Bin: four walls on the table (the table is its floor); inner half-size 0.08 m, 0.06 m tall. -->
    <geom name="bin_front" class="scenery" type="box" pos="0.085 0.23 0.03" size="0.005 0.09 0.03"
          rgba="0.25 0.25 0.28 1"/>
    <geom name="bin_back" class="scenery" type="box" pos="-0.085 0.23 0.03" size="0.005 0.09 0.03"
          rgba="0.25 0.25 0.28 1"/>
    <geom name="bin_left" class="scenery" type="box" pos="0 0.145 0.03" size="0.08 0.005 0.03"
          rgba="0.25 0.25 0.28 1"/>
    <geom name="bin_right" class="scenery" type="box" pos="0 0.315 0.03" size="0.08 0.005 0.03"
          rgba="0.25 0.25 0.28 1"/>

    <camera name="third_person" mode="fixed" pos="0.85 0 0.55" fovy="45"
            xyaxes="0 1 0 -0.543 0 0.840"/>

    <!-- Cartesian carriage: x/y/z slides; its origin is the grasp point (between the fingertips). -->
    <body name="carriage" pos="0 0 0" gravcomp="1">
      <joint name="slide_x" type="slide" axis="1 0 0" range="-0.3 0.3" damping="120"/>
      <joint name="slide_y" type="slide" axis="0 1 0" range="-0.45 0.45" damping="120"/>
      <joint name="slide_z" type="slide" axis="0 0 1" range="0.02 0.45" damping="120"/>
      <!-- The forearm: a visual link from the wrist up and back, so the arm sweeps through the
           third-person view as the hand moves (mass set so the carriage has sensible inertia). -->
      <geom name="forearm" type="capsule" fromto="0 0 0.09 -0.30 0 0.42" size="0.03"
            rgba="0.85 0.85 0.88 1" mass="0.5"/>
      <body name="hand" pos="0 0 0" gravcomp="1">
        <joint name="yaw" type="hinge" axis="0 0 1" range="-3.1416 3.1416" damping="2"/>
        <geom name="palm" class="gripper" type="box" pos="0 0 0.05" size="0.02 0.055 0.012"
              rgba="0.2 0.2 0.22 1" mass="0.2"/>
        <site name="grasp" pos="0 0 0" size="0.005"/>
        <camera name="wrist" mode="fixed" pos="0.035 0 0.05" fovy="75" xyaxes="0 1 0 -1 0 0"/>
        <body name="finger_left" pos="0 0.006 0" gravcomp="1">
          <joint name="finger_left" type="slide" axis="0 1 0" range="0 0.04" damping="3"/>
          <geom name="finger_left" class="gripper" type="box" pos="0 0 0.01" size="0.012 0.006 0.03"
                rgba="0.3 0.3 0.34 1" mass="0.03"/>
        </body>
        <body name="finger_right" pos="0 -0.006 0" gravcomp="1">
          <joint name="finger_right" type="slide" axis="0 -1 0" range="0 0.04" damping="3"/>
          <geom name="finger_right" class="gripper" type="box" pos="0 0 0.01" size="0.012 0.006 0.03"
                rgba="0.3 0.3 0.34 1" mass="0.03"/>
        </body>
      </body>
    </body>

    <body name="cube_red" pos="0.1 -0.1 0.02">
      <freejoint name="cube_red"/>
      <geom name="cube_red" class="cube" rgba="0.85 0.12 0.1 1"/>
    </body>
    <body name="cube_green" pos="0.0 -0.1 0.02">
      <freejoint name="cube_green"/>
      <geom name="cube_green" class="cube" rgba="0.15 0.7 0.2 1"/>
    </body>
    <body name="cube_blue" pos="-0.1 -0.1 0.02">
      <freejoint name="cube_blue"/>
      <geom name="cube_blue" class="cube" rgba="0.12 0.3 0.85 1"/>
    </body>
  </worldbody>

  <actuator>
    <position name="x" joint="slide_x" kp="3000" ctrlrange="-0.3 0.3" forcerange="-200 200"/>
    <position name="y" joint="slide_y" kp="3000" ctrlrange="-0.45 0.45" forcerange="-200 200"/>
    <position name="z" joint="slide_z" kp="3000" ctrlrange="0.02 0.45" forcerange="-200 200"/>
    <position name="yaw" joint="yaw" kp="40" ctrlrange="-3.1416 3.1416" forcerange="-20 20"/>
    <position name="finger_left" joint="finger_left" kp="300" ctrlrange="0 0.04" forcerange="-12 12"/>
    <position name="finger_right" joint="finger_right" kp="300" ctrlrange="0 0.04" forcerange="-12 12"/>
  </actuator>
</mujoco>

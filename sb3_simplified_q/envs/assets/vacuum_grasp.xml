<!--
VacuumGrasp-v0 scene: a 6-DoF arm with a suction cup over a bin on a table.

The arm is a simplified industrial arm (UR-like, between a UR5e and a UR10e: 0.55 m upper arm, 0.5 m forearm) made of
capsules and cylinders: base yaw, shoulder pitch, elbow pitch, wrist pitch, wrist roll, tool yaw. Arm links do
not collide with each other (contype 1 / conaffinity 2); they collide with the bin, the table and the items
(contype 2 / conaffinity 3). Each joint is driven by an integrated-velocity servo, so a joint velocity command
is held as a position target. The suction cup is an `adhesion` actuator on the cup body; the cup geom has a 1 cm
margin and gap, so it attracts an item within 1 cm without touching it. The items are added by the env; a loose
foam pad lies in the bin with them.
-->
<mujoco model="vacuum_grasp">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.004" integrator="implicitfast" cone="elliptic">
    <flag multiccd="enable"/>
  </option>

  <visual>
    <!-- no shadows, no multisampling and coarse tessellation: the 64x64 wrist camera renders in well under 1 ms -->
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="6"/>
    <global offwidth="320" offheight="240"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0 0 0"/>
    <map znear="0.01"/>
  </visual>

  <asset>
    <material name="floor" rgba="0.5 0.5 0.52 1"/>
    <material name="table" rgba="0.62 0.55 0.45 1"/>
    <material name="bin" rgba="0.2 0.35 0.6 1"/>
    <material name="bin_floor" rgba="0.28 0.42 0.66 1"/>
    <material name="arm" rgba="0.75 0.77 0.8 1"/>
    <material name="joint" rgba="0.15 0.3 0.55 1"/>
    <material name="cup" rgba="0.1 0.1 0.1 1"/>
  </asset>

  <default>
    <default class="arm">
      <joint type="hinge" damping="2" armature="0.05" limited="true"/>
      <geom contype="1" conaffinity="2" material="arm" condim="3" density="1500"/>
      <default class="joint_geom">
        <geom type="cylinder" material="joint"/>
      </default>
    </default>
    <default class="static">
      <geom contype="2" conaffinity="3" condim="3" friction="0.8 0.005 0.0001"/>
    </default>
  </default>

  <worldbody>
    <light name="key" pos="0.6 -0.6 1.6" dir="0 0.5 -1" diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="2 2 0.1" material="floor" contype="0" conaffinity="0"/>

    <!-- table top at z = 0 -->
    <geom name="table" class="static" type="box" pos="0.45 0 -0.025" size="0.75 0.6 0.025" material="table"/>

    <!-- bin: inner half sizes 0.2 x 0.15 m, walls 0.12 m high -->
    <body name="bin" pos="0.6 0 0">
      <geom name="bin_floor" class="static" type="box" pos="0 0 0.005" size="0.21 0.16 0.005" material="bin_floor"/>
      <geom name="bin_wall_xn" class="static" type="box" pos="-0.205 0 0.065" size="0.005 0.16 0.055" material="bin"/>
      <geom name="bin_wall_xp" class="static" type="box" pos="0.205 0 0.065" size="0.005 0.16 0.055" material="bin"/>
      <geom name="bin_wall_yn" class="static" type="box" pos="0 -0.155 0.065" size="0.21 0.005 0.055" material="bin"/>
      <geom name="bin_wall_yp" class="static" type="box" pos="0 0.155 0.065" size="0.21 0.005 0.055" material="bin"/>
    </body>

    <!-- a loose foam pad in the bin: items dropped on it lie tilted -->
    <body name="padding" pos="0.6 0 0.03">
      <freejoint name="padding_free"/>
      <geom name="padding" class="static" type="box" size="0.05 0.04 0.018" mass="0.3" rgba="0.62 0.6 0.52 1" solref="0.02 1"/>
    </body>

    <!-- third-person camera for render_mode="rgb_array" -->
    <camera name="scene" pos="1.2 -0.75 0.8" mode="targetbody" target="bin" fovy="45"/>

    <!-- arm -->
    <body name="base" pos="0 0 0" childclass="arm" gravcomp="1">
      <geom name="base_link" class="joint_geom" size="0.075 0.05" pos="0 0 0.05"/>
      <body name="shoulder" pos="0 0 0.16" gravcomp="1">
        <joint name="shoulder_pan" axis="0 0 1" range="-2.4 2.4"/>
        <geom name="shoulder_link" class="joint_geom" size="0.065 0.06" pos="0 0 -0.04"/>
        <body name="upper_arm" pos="0 0 0" gravcomp="1">
          <joint name="shoulder_lift" axis="0 1 0" range="-2.6 0.4"/>
          <geom name="shoulder_cap" class="joint_geom" size="0.06 0.06" quat="0.7071 0.7071 0 0"/>
          <geom name="upper_arm_link" type="capsule" size="0.05" fromto="0.05 0 0 0.5 0 0"/>
          <body name="forearm" pos="0.55 0 0" gravcomp="1">
            <joint name="elbow" axis="0 1 0" range="0.15 2.8"/>
            <geom name="elbow_cap" class="joint_geom" size="0.05 0.05" quat="0.7071 0.7071 0 0"/>
            <geom name="forearm_link" type="capsule" size="0.04" fromto="0.05 0 0 0.45 0 0"/>
            <body name="wrist1" pos="0.5 0 0" gravcomp="1">
              <joint name="wrist_pitch" axis="0 1 0" range="-2.2 2.2"/>
              <geom name="wrist1_cap" class="joint_geom" size="0.045 0.045" quat="0.7071 0.7071 0 0"/>
              <geom name="wrist1_link" type="capsule" size="0.035" fromto="0 0 -0.02 0 0 -0.07"/>
              <body name="wrist2" pos="0 0 -0.09" gravcomp="1">
                <joint name="wrist_roll" axis="1 0 0" range="-1.5 1.5"/>
                <geom name="wrist2_cap" class="joint_geom" size="0.04 0.04" quat="0.7071 0 0.7071 0"/>
                <geom name="wrist2_link" type="capsule" size="0.032" fromto="0 0 -0.02 0 0 -0.06"/>
                <body name="wrist3" pos="0 0 -0.08" gravcomp="1">
                  <joint name="tool_yaw" axis="0 0 1" range="-3.0 3.0"/>
                  <geom name="flange" class="joint_geom" size="0.038 0.012"/>
                  <geom name="camera_housing" type="box" size="0.018 0.02 0.015" pos="0.055 0 -0.005"/>
                  <camera name="wrist" pos="0.055 0 -0.022" xyaxes="0 -1 0 1 0 0" fovy="75"/>
                  <geom name="tool_stem" type="cylinder" size="0.012 0.025" pos="0 0 -0.035"/>
                  <body name="cup" pos="0 0 -0.06" gravcomp="1">
                    <geom name="bellows" type="cylinder" size="0.02 0.006" pos="0 0 0" material="cup" contype="0" conaffinity="0"/>
                    <geom name="cup_lip" type="cylinder" size="0.025 0.006" pos="0 0 -0.012" material="cup" contype="0" conaffinity="0"/>
                    <!-- the collision and suction face of the cup: a box gives several contacts with a flat face -->
                    <geom name="cup" type="box" size="0.022 0.022 0.006" pos="0 0 -0.012" group="3"
                          margin="0.01" gap="0.01" friction="1.2 0.01 0.001"/>
                    <site name="tcp" pos="0 0 -0.018" zaxis="0 0 -1" size="0.004" rgba="1 0 0 0"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <intvelocity name="v_shoulder_pan" joint="shoulder_pan" kp="3000" dampratio="1" actrange="-2.4 2.4" forcerange="-150 150"/>
    <intvelocity name="v_shoulder_lift" joint="shoulder_lift" kp="3000" dampratio="1" actrange="-2.6 0.4" forcerange="-150 150"/>
    <intvelocity name="v_elbow" joint="elbow" kp="3000" dampratio="1" actrange="0.15 2.8" forcerange="-150 150"/>
    <intvelocity name="v_wrist_pitch" joint="wrist_pitch" kp="800" dampratio="1" actrange="-2.2 2.2" forcerange="-40 40"/>
    <intvelocity name="v_wrist_roll" joint="wrist_roll" kp="800" dampratio="1" actrange="-1.5 1.5" forcerange="-40 40"/>
    <intvelocity name="v_tool_yaw" joint="tool_yaw" kp="800" dampratio="1" actrange="-3.0 3.0" forcerange="-40 40"/>
    <adhesion name="suction" body="cup" ctrlrange="0 1" gain="200"/>
  </actuator>
</mujoco>

<!--
  Differential-drive base for the continual-area-sweeping testbed.

  Frame: the root body `robot` has its origin on the floor, midway between the two wheel contacts;
  +x points forward, +y to the left, +z up. Two actuated wheels (velocity actuators `left_wheel`,
  `right_wheel`, commands in rad/s) and one passive, frictionless ball caster at the rear.
  Collision is three spheres against the floor (two wheels, the caster) and one cylinder for the
  chassis, so a drive on a plane costs three contacts.
-->
<mujoco model="robot">
  <compiler angle="radian" autolimits="true"/>

  <option timestep="0.005" integrator="implicitfast"/>

  <default>
    <default class="robot">
      <default class="robot_visual">
        <geom group="2" contype="0" conaffinity="0" mass="0"/>
      </default>
      <default class="robot_collision">
        <geom group="3" rgba="0.9 0.4 0.1 0.5"/>
        <default class="robot_tire">
          <geom type="sphere" size="0.075" friction="1.2 0.005 0.0001" condim="3"/>
        </default>
        <default class="robot_caster">
          <!-- priority 1 makes this geom's condim 1 (no friction) win against the floor's -->
          <geom type="sphere" size="0.035" condim="1" priority="1"/>
        </default>
      </default>
      <default class="robot_wheel_joint">
        <joint type="hinge" axis="0 1 0" armature="0.005"/>
      </default>
      <default class="robot_wheel_motor">
        <velocity kv="1.5" ctrlrange="-12 12" forcerange="-2 2"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="robot_body_mat" rgba="0.85 0.85 0.88 1"/>
    <material name="robot_top_mat" rgba="0.15 0.35 0.75 1"/>
    <material name="robot_tire_mat" rgba="0.1 0.1 0.1 1"/>
    <material name="robot_hub_mat" rgba="0.6 0.6 0.6 1"/>
  </asset>

  <worldbody>
    <body name="robot" childclass="robot">
      <freejoint name="robot_root"/>
      <!-- chassis 14 kg, centre of mass 5 cm behind the axle, between the wheels and the caster -->
      <inertial pos="-0.05 0 0.14" mass="14" diaginertia="0.26 0.26 0.42"/>
      <geom name="chassis" class="robot_collision" type="cylinder" size="0.25 0.1" pos="0 0 0.18"/>
      <geom name="caster" class="robot_caster" pos="-0.19 0 0.035"/>
      <geom class="robot_visual" type="cylinder" size="0.25 0.1" pos="0 0 0.18" material="robot_body_mat"/>
      <geom class="robot_visual" type="cylinder" size="0.2 0.015" pos="0 0 0.295" material="robot_top_mat"/>
      <geom class="robot_visual" type="box" size="0.03 0.08 0.02" pos="0.2 0 0.25" material="robot_top_mat"/>
      <geom class="robot_visual" type="sphere" size="0.035" pos="-0.19 0 0.035" material="robot_hub_mat"/>
      <site name="imu" pos="0 0 0.2" size="0.01"/>

      <body name="left_wheel_link" pos="0 0.17 0.075">
        <inertial pos="0 0 0" mass="0.6" diaginertia="0.0011 0.0017 0.0011"/>
        <joint name="left_wheel_joint" class="robot_wheel_joint"/>
        <geom name="left_wheel_tire" class="robot_tire"/>
        <geom class="robot_visual" type="cylinder" size="0.075 0.02" zaxis="0 1 0" material="robot_tire_mat"/>
        <geom class="robot_visual" type="box" size="0.05 0.022 0.01" material="robot_hub_mat"/>
      </body>
      <body name="right_wheel_link" pos="0 -0.17 0.075">
        <inertial pos="0 0 0" mass="0.6" diaginertia="0.0011 0.0017 0.0011"/>
        <joint name="right_wheel_joint" class="robot_wheel_joint"/>
        <geom name="right_wheel_tire" class="robot_tire"/>
        <geom class="robot_visual" type="cylinder" size="0.075 0.02" zaxis="0 1 0" material="robot_tire_mat"/>
        <geom class="robot_visual" type="box" size="0.05 0.022 0.01" material="robot_hub_mat"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <velocity name="left_wheel" class="robot_wheel_motor" joint="left_wheel_joint"/>
    <velocity name="right_wheel" class="robot_wheel_motor" joint="right_wheel_joint"/>
  </actuator>

  <sensor>
    <framepos name="robot_pos" objtype="body" objname="robot"/>
    <framequat name="robot_quat" objtype="body" objname="robot"/>
    <gyro name="robot_gyro" site="imu"/>
    <velocimeter name="robot_velocimeter" site="imu"/>
    <jointvel name="left_wheel_vel" joint="left_wheel_joint"/>
    <jointvel name="right_wheel_vel" joint="right_wheel_joint"/>
  </sensor>
</mujoco>

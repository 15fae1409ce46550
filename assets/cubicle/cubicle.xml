<!--
  An office cubicle: three 1.2 m partition panels around a desk, open on the -y side.

  One body, `cubicle`, with its origin on the floor at the centre of its 2.5 m x 2.5 m footprint;
  +y points from the opening to the back panel. The body carries no joint: a scene places it (its
  loader makes it a mocap body so that it can be moved between runs without recompiling).
  Collision is four boxes (three panels and the desk's full volume), class `cubicle_collision`
  (group 3); the visual geoms are class `cubicle_visual` (group 2, no contacts).
  The desk top's centre is at (0, 0.85, 0.75) in the cubicle frame.
-->
<mujoco model="cubicle">
  <compiler angle="degree"/>

  <default>
    <default class="cubicle">
      <default class="cubicle_visual">
        <geom type="box" group="2" contype="0" conaffinity="0" mass="0"/>
      </default>
      <default class="cubicle_collision">
        <geom type="box" group="3" rgba="0.9 0.7 0.1 0.4"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="cubicle_panel_mat" rgba="0.45 0.52 0.60 1"/>
    <material name="cubicle_trim_mat" rgba="0.30 0.30 0.32 1"/>
    <material name="cubicle_desk_mat" rgba="0.80 0.68 0.50 1"/>
    <material name="cubicle_screen_mat" rgba="0.08 0.08 0.10 1"/>
  </asset>

  <worldbody>
    <body name="cubicle" childclass="cubicle">
      <geom name="panel_back" class="cubicle_collision" pos="0 1.225 0.6" size="1.25 0.025 0.6"/>
      <geom name="panel_left" class="cubicle_collision" pos="-1.225 0 0.6" size="0.025 1.2 0.6"/>
      <geom name="panel_right" class="cubicle_collision" pos="1.225 0 0.6" size="0.025 1.2 0.6"/>
      <geom name="desk" class="cubicle_collision" pos="0 0.85 0.375" size="1.0 0.35 0.375"/>

      <geom class="cubicle_visual" pos="0 1.225 0.6" size="1.25 0.025 0.6" material="cubicle_panel_mat"/>
      <geom class="cubicle_visual" pos="-1.225 0 0.6" size="0.025 1.2 0.6" material="cubicle_panel_mat"/>
      <geom class="cubicle_visual" pos="1.225 0 0.6" size="0.025 1.2 0.6" material="cubicle_panel_mat"/>
      <geom class="cubicle_visual" pos="0 1.225 1.21" size="1.26 0.03 0.01" material="cubicle_trim_mat"/>
      <geom class="cubicle_visual" pos="-1.225 0 1.21" size="0.03 1.21 0.01" material="cubicle_trim_mat"/>
      <geom class="cubicle_visual" pos="1.225 0 1.21" size="0.03 1.21 0.01" material="cubicle_trim_mat"/>
      <geom class="cubicle_visual" pos="0 0.85 0.735" size="1.0 0.35 0.015" material="cubicle_desk_mat"/>
      <geom class="cubicle_visual" pos="-0.97 0.85 0.36" size="0.02 0.33 0.36" material="cubicle_desk_mat"/>
      <geom class="cubicle_visual" pos="0.97 0.85 0.36" size="0.02 0.33 0.36" material="cubicle_desk_mat"/>
      <geom class="cubicle_visual" pos="0 1.05 0.95" size="0.3 0.02 0.18" material="cubicle_screen_mat"/>
    </body>
  </worldbody>
</mujoco>

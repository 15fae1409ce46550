<!--
  The paper's experiment room on its own: one empty 15 m x 15 m room (inner faces), 0.2 m walls,
  1 m high, nothing else. The floor is centred at the origin and ends at the walls' outer faces.
  Same conventions as house.xml: collision boxes in group 3, visual boxes in group 2.
-->
<mujoco model="empty_room">
  <compiler angle="degree"/>

  <option timestep="0.005" integrator="implicitfast"/>

  <visual>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
    <global offwidth="1200" offheight="1200"/>
  </visual>

  <default>
    <default class="room">
      <default class="room_visual">
        <geom type="box" group="2" contype="0" conaffinity="0" material="room_wall_mat"/>
      </default>
      <default class="room_collision">
        <geom type="box" group="3" rgba="0.2 0.6 0.9 0.4"/>
      </default>
    </default>
  </default>

  <asset>
    <texture name="room_floor_tex" type="2d" builtin="checker" rgb1="0.78 0.74 0.66"
      rgb2="0.72 0.68 0.60" width="512" height="512"/>
    <material name="room_floor_mat" texture="room_floor_tex" texrepeat="15 15"/>
    <material name="room_wall_mat" rgba="0.93 0.93 0.90 1"/>
  </asset>

  <worldbody>
    <light name="sun" directional="true" pos="0 0 30" dir="0.2 0.3 -1" diffuse="0.5 0.5 0.5"/>
    <camera name="top" pos="0 0 30" xyaxes="1 0 0 0 1 0" projection="orthographic" fovy="16"/>
    <geom name="floor" type="plane" size="7.7 7.7 0.05" material="room_floor_mat"/>
    <site name="robot_start" pos="0 -6 0" euler="0 0 90" size="0.05" group="5"/>
    <!-- where a randomised cubicle may stand: the room between its walls' inner faces -->
    <site name="cubicle_region" type="box" pos="0 0 0" size="7.5 7.5 0.01" group="5"/>

    <geom name="wall_north" class="room_collision" pos="0 7.6 0.5" size="7.7 0.1 0.5"/>
    <geom class="room_visual" pos="0 7.6 0.5" size="7.7 0.1 0.5"/>
    <geom name="wall_south" class="room_collision" pos="0 -7.6 0.5" size="7.7 0.1 0.5"/>
    <geom class="room_visual" pos="0 -7.6 0.5" size="7.7 0.1 0.5"/>
    <geom name="wall_east" class="room_collision" pos="7.6 0 0.5" size="0.1 7.5 0.5"/>
    <geom class="room_visual" pos="7.6 0 0.5" size="0.1 7.5 0.5"/>
    <geom name="wall_west" class="room_collision" pos="-7.6 0 0.5" size="0.1 7.5 0.5"/>
    <geom class="room_visual" pos="-7.6 0 0.5" size="0.1 7.5 0.5"/>
  </worldbody>
</mujoco>

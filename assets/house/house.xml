<!--
  A 30 m x 30 m single-storey house for continual area sweeping (see README.md for the floor plan).

  World frame: the floor is centred at the origin, x east, y north, z up, metres. Every wall and
  every piece of furniture is a box: one collision box (class `house_collision`, group 3) and the
  visual geoms (class `house_visual`, group 2, no contacts). Walls are 1 m high so a top-down
  camera sees into every room.
-->
<mujoco model="house">
  <compiler angle="degree"/>

  <option timestep="0.005" integrator="implicitfast"/>

  <visual>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
    <global offwidth="1200" offheight="1200"/>
  </visual>

  <default>
    <default class="house">
      <default class="house_visual">
        <geom type="box" group="2" contype="0" conaffinity="0"/>
        <default class="house_wall_visual">
          <geom material="house_wall_mat"/>
        </default>
      </default>
      <default class="house_collision">
        <geom type="box" group="3" rgba="0.2 0.6 0.9 0.4"/>
      </default>
    </default>
  </default>

  <asset>
    <texture name="house_floor_tex" type="2d" builtin="checker" rgb1="0.78 0.74 0.66"
      rgb2="0.72 0.68 0.60" width="512" height="512"/>
    <material name="house_floor_mat" texture="house_floor_tex" texrepeat="30 30"/>
    <material name="house_wall_mat" rgba="0.93 0.93 0.90 1"/>
    <material name="house_wood_mat" rgba="0.55 0.38 0.22 1"/>
    <material name="house_counter_mat" rgba="0.45 0.45 0.48 1"/>
    <material name="house_fabric_mat" rgba="0.30 0.42 0.55 1"/>
    <material name="house_bed_mat" rgba="0.85 0.80 0.70 1"/>
    <material name="house_tile_mat" rgba="0.80 0.88 0.90 1"/>
  </asset>

  <worldbody>
    <light name="sun" directional="true" pos="0 0 30" dir="0.2 0.3 -1" diffuse="0.5 0.5 0.5"/>
    <camera name="top" pos="0 0 40" xyaxes="1 0 0 0 1 0" projection="orthographic" fovy="31"/>
    <geom name="floor" type="plane" size="15 15 0.05" material="house_floor_mat"/>
    <!-- default robot start: the open room, just north of its archway, facing north -->
    <site name="robot_start" pos="-7.5 1.5 0" euler="0 0 90" size="0.05" group="5"/>
    <!-- where a randomised cubicle may stand: the open room between its walls' inner faces -->
    <site name="cubicle_region" type="box" pos="-7.4375 7.4375 0" size="7.3625 7.3625 0.01" group="5"/>

    <!-- outer walls: 0.2 m thick, outer faces on the floor's edges -->
    <geom name="wall_north" class="house_collision" pos="0 14.9 0.5" size="15 0.1 0.5"/>
    <geom class="house_wall_visual" pos="0 14.9 0.5" size="15 0.1 0.5"/>
    <geom name="wall_south" class="house_collision" pos="0 -14.9 0.5" size="15 0.1 0.5"/>
    <geom class="house_wall_visual" pos="0 -14.9 0.5" size="15 0.1 0.5"/>
    <geom name="wall_east" class="house_collision" pos="14.9 0 0.5" size="0.1 14.8 0.5"/>
    <geom class="house_wall_visual" pos="14.9 0 0.5" size="0.1 14.8 0.5"/>
    <geom name="wall_west" class="house_collision" pos="-14.9 0 0.5" size="0.1 14.8 0.5"/>
    <geom class="house_wall_visual" pos="-14.9 0 0.5" size="0.1 14.8 0.5"/>

    <!-- corridor, north side (y = 0): archway x in [-8.5, -6.5] to the open room,
         door x in [6.3, 7.7] to the study -->
    <geom name="corridor_n_west" class="house_collision" pos="-11.65 0 0.5" size="3.15 0.075 0.5"/>
    <geom class="house_wall_visual" pos="-11.65 0 0.5" size="3.15 0.075 0.5"/>
    <geom name="corridor_n_mid" class="house_collision" pos="-0.1 0 0.5" size="6.4 0.075 0.5"/>
    <geom class="house_wall_visual" pos="-0.1 0 0.5" size="6.4 0.075 0.5"/>
    <geom name="corridor_n_east" class="house_collision" pos="11.25 0 0.5" size="3.55 0.075 0.5"/>
    <geom class="house_wall_visual" pos="11.25 0 0.5" size="3.55 0.075 0.5"/>

    <!-- corridor, south side (y = -2.5): doors x in [-10.7, -9.3], [-0.7, 0.7], [9.3, 10.7] -->
    <geom name="corridor_s_1" class="house_collision" pos="-12.75 -2.5 0.5" size="2.05 0.075 0.5"/>
    <geom class="house_wall_visual" pos="-12.75 -2.5 0.5" size="2.05 0.075 0.5"/>
    <geom name="corridor_s_2" class="house_collision" pos="-5 -2.5 0.5" size="4.3 0.075 0.5"/>
    <geom class="house_wall_visual" pos="-5 -2.5 0.5" size="4.3 0.075 0.5"/>
    <geom name="corridor_s_3" class="house_collision" pos="5 -2.5 0.5" size="4.3 0.075 0.5"/>
    <geom class="house_wall_visual" pos="5 -2.5 0.5" size="4.3 0.075 0.5"/>
    <geom name="corridor_s_4" class="house_collision" pos="12.75 -2.5 0.5" size="2.05 0.075 0.5"/>
    <geom class="house_wall_visual" pos="12.75 -2.5 0.5" size="2.05 0.075 0.5"/>

    <!-- south rooms: dividers at x = -5 and x = 5, y in [-14.8, -2.575] -->
    <geom name="divider_sw" class="house_collision" pos="-5 -8.6875 0.5" size="0.075 6.1125 0.5"/>
    <geom class="house_wall_visual" pos="-5 -8.6875 0.5" size="0.075 6.1125 0.5"/>
    <geom name="divider_se" class="house_collision" pos="5 -8.6875 0.5" size="0.075 6.1125 0.5"/>
    <geom class="house_wall_visual" pos="5 -8.6875 0.5" size="0.075 6.1125 0.5"/>

    <!-- open room, east wall (x = 0): door y in [11, 12.4] to the kitchen -->
    <geom name="open_room_e_south" class="house_collision" pos="0 5.5375 0.5" size="0.075 5.4625 0.5"/>
    <geom class="house_wall_visual" pos="0 5.5375 0.5" size="0.075 5.4625 0.5"/>
    <geom name="open_room_e_north" class="house_collision" pos="0 13.6 0.5" size="0.075 1.2 0.5"/>
    <geom class="house_wall_visual" pos="0 13.6 0.5" size="0.075 1.2 0.5"/>

    <!-- kitchen / study divider (y = 7.5): door x in [11, 12.4] -->
    <geom name="kitchen_s_west" class="house_collision" pos="5.5375 7.5 0.5" size="5.4625 0.075 0.5"/>
    <geom class="house_wall_visual" pos="5.5375 7.5 0.5" size="5.4625 0.075 0.5"/>
    <geom name="kitchen_s_east" class="house_collision" pos="13.6 7.5 0.5" size="1.2 0.075 0.5"/>
    <geom class="house_wall_visual" pos="13.6 7.5 0.5" size="1.2 0.075 0.5"/>

    <!-- kitchen: counter along the north wall, dining table -->
    <geom name="kitchen_counter" class="house_collision" pos="6 14.5 0.45" size="4 0.3 0.45"/>
    <geom class="house_visual" pos="6 14.5 0.42" size="4 0.3 0.42" material="house_wood_mat"/>
    <geom class="house_visual" pos="6 14.5 0.87" size="4 0.3 0.03" material="house_counter_mat"/>
    <geom name="dining_table" class="house_collision" pos="7 10.5 0.375" size="0.9 0.5 0.375"/>
    <geom class="house_visual" pos="7 10.5 0.73" size="0.9 0.5 0.02" material="house_wood_mat"/>
    <geom class="house_visual" pos="6.15 10.05 0.355" size="0.04 0.04 0.355" material="house_wood_mat"/>
    <geom class="house_visual" pos="7.85 10.05 0.355" size="0.04 0.04 0.355" material="house_wood_mat"/>
    <geom class="house_visual" pos="6.15 10.95 0.355" size="0.04 0.04 0.355" material="house_wood_mat"/>
    <geom class="house_visual" pos="7.85 10.95 0.355" size="0.04 0.04 0.355" material="house_wood_mat"/>

    <!-- study: desk against the east wall, shelves along the divider -->
    <geom name="study_desk" class="house_collision" pos="14.3 4 0.375" size="0.4 0.8 0.375"/>
    <geom class="house_visual" pos="14.3 4 0.375" size="0.4 0.8 0.375" material="house_wood_mat"/>
    <geom name="study_shelves" class="house_collision" pos="4 7.15 0.5" size="2 0.2 0.5"/>
    <geom class="house_visual" pos="4 7.15 0.5" size="2 0.2 0.5" material="house_wood_mat"/>

    <!-- west bedroom: bed, wardrobe -->
    <geom name="bed_west" class="house_collision" pos="-12.5 -12.5 0.25" size="1.0 0.8 0.25"/>
    <geom class="house_visual" pos="-12.5 -12.5 0.25" size="1.0 0.8 0.25" material="house_bed_mat"/>
    <geom name="wardrobe" class="house_collision" pos="-14.5 -6 0.5" size="0.3 1.0 0.5"/>
    <geom class="house_visual" pos="-14.5 -6 0.5" size="0.3 1.0 0.5" material="house_wood_mat"/>

    <!-- middle room (bathroom / laundry): cabinet, tub -->
    <geom name="laundry_cabinet" class="house_collision" pos="0 -14.5 0.45" size="1.5 0.3 0.45"/>
    <geom class="house_visual" pos="0 -14.5 0.45" size="1.5 0.3 0.45" material="house_tile_mat"/>
    <geom name="bathtub" class="house_collision" pos="3.5 -12 0.3" size="0.4 0.85 0.3"/>
    <geom class="house_visual" pos="3.5 -12 0.3" size="0.4 0.85 0.3" material="house_tile_mat"/>

    <!-- east bedroom / lounge: bed, sofa (seat and back), coffee table -->
    <geom name="bed_east" class="house_collision" pos="12.5 -12.5 0.25" size="1.0 0.8 0.25"/>
    <geom class="house_visual" pos="12.5 -12.5 0.25" size="1.0 0.8 0.25" material="house_bed_mat"/>
    <geom name="sofa_seat" class="house_collision" pos="8.5 -14.3 0.22" size="1.0 0.45 0.22"/>
    <geom class="house_visual" pos="8.5 -14.3 0.22" size="1.0 0.45 0.22" material="house_fabric_mat"/>
    <geom name="sofa_back" class="house_collision" pos="8.5 -14.65 0.4" size="1.0 0.1 0.4"/>
    <geom class="house_visual" pos="8.5 -14.65 0.4" size="1.0 0.1 0.4" material="house_fabric_mat"/>
    <geom name="coffee_table" class="house_collision" pos="8.5 -12.6 0.2" size="0.6 0.35 0.2"/>
    <geom class="house_visual" pos="8.5 -12.6 0.2" size="0.6 0.35 0.2" material="house_wood_mat"/>
  </worldbody>
</mujoco>

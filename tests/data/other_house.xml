<!--
  A house the project's assets know nothing about, for the loader's tests: a 16 m x 10 m floor
  centred at (40, -10) (not the origin), an unnamed floor plane, no default classes (every geom
  collides and is visible), three rooms joined by doorways, a wall at 30 degrees, a round pillar,
  a table; no cubicle and no robot_start site.
-->
<mujoco model="other_house">
  <compiler angle="degree"/>

  <worldbody>
    <light directional="true" pos="40 -10 20" dir="0 0 -1"/>
    <geom type="plane" pos="40 -10 0" size="8 5 0.05" rgba="0.7 0.7 0.6 1"/>

    <geom name="outer_n" type="box" pos="40 -5.1 0.4" size="8 0.1 0.4" rgba="0.9 0.9 0.9 1"/>
    <geom name="outer_s" type="box" pos="40 -14.9 0.4" size="8 0.1 0.4" rgba="0.9 0.9 0.9 1"/>
    <geom name="outer_w" type="box" pos="32.1 -10 0.4" size="0.1 4.8 0.4" rgba="0.9 0.9 0.9 1"/>
    <geom name="outer_e" type="box" pos="47.9 -10 0.4" size="0.1 4.8 0.4" rgba="0.9 0.9 0.9 1"/>

    <!-- west room | east rooms: x = 38, doorway y in [-9.5, -8.2] -->
    <geom name="split_x_south" type="box" pos="38 -12.15 0.4" size="0.06 2.65 0.4" rgba="0.8 0.8 0.9 1"/>
    <geom name="split_x_north" type="box" pos="38 -6.7 0.4" size="0.06 1.5 0.4" rgba="0.8 0.8 0.9 1"/>
    <!-- north-east | south-east room: y = -10, doorway x in [43, 44.4] -->
    <geom name="split_y_west" type="box" pos="40.53 -10 0.4" size="2.47 0.06 0.4" rgba="0.8 0.8 0.9 1"/>
    <geom name="split_y_east" type="box" pos="46.1 -10 0.4" size="1.7 0.06 0.4" rgba="0.8 0.8 0.9 1"/>

    <geom name="slanted_wall" type="box" pos="44.5 -12.6 0.4" euler="0 0 30" size="1.2 0.06 0.4"
      rgba="0.8 0.5 0.5 1"/>
    <geom name="pillar" type="cylinder" pos="35 -12 0.4" size="0.3 0.4" rgba="0.6 0.6 0.6 1"/>
    <geom name="table" type="box" pos="45.5 -7.5 0.37" size="0.8 0.5 0.37" rgba="0.55 0.4 0.25 1"/>
  </worldbody>
</mujoco>

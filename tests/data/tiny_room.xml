<!--
  A tiny room for the off-policy training test: a 6 m x 6 m floor (60 x 60 costmap cells) inside
  0.2 m walls, no furniture, one periodic event source in the north-east corner.
-->
<mujoco model="tiny_room">
  <compiler angle="degree"/>
  <option timestep="0.005" integrator="implicitfast"/>

  <worldbody>
    <light directional="true" pos="0 0 10" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="3 3 0.05" rgba="0.7 0.7 0.6 1"/>
    <site name="robot_start" pos="-1.8 -1.8 0" euler="0 0 90" size="0.05" group="5"/>
    <geom name="wall_n" type="box" pos="0 2.9 0.4" size="3 0.1 0.4"/>
    <geom name="wall_s" type="box" pos="0 -2.9 0.4" size="3 0.1 0.4"/>
    <geom name="wall_e" type="box" pos="2.9 0 0.4" size="0.1 2.8 0.4"/>
    <geom name="wall_w" type="box" pos="-2.9 0 0.4" size="0.1 2.8 0.4"/>
    <site name="event_source_corner" pos="2.2 2.2 0.05" size="0.1" rgba="1 0.1 0.1 1" group="4"/>
  </worldbody>

  <custom>
    <numeric name="event_source_corner/period_s" data="10"/>
  </custom>
</mujoco>

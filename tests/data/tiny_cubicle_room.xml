<!--
  A small room with the project's cubicle, for the house model's tests: an 8 m x 8 m floor inside
  0.2 m walls, the cubicle free to stand anywhere in the room (the cubicle_region site), one
  source on its desk (every 10 s) and one fixed in the south-west corner (0.05 per second).
-->
<mujoco model="tiny_cubicle_room">
  <compiler angle="degree"/>
  <option timestep="0.005" integrator="implicitfast"/>

  <asset>
    <model name="cubicle_model" file="../../assets/cubicle/cubicle.xml"/>
  </asset>

  <worldbody>
    <light directional="true" pos="0 0 10" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="4 4 0.05" rgba="0.7 0.7 0.6 1"/>
    <site name="robot_start" pos="-3 -3 0" euler="0 0 90" size="0.05" group="5"/>
    <site name="cubicle_region" type="box" pos="0 0 0" size="3.8 3.8 0.01" group="5"/>
    <geom name="wall_n" type="box" pos="0 3.9 0.4" size="4 0.1 0.4"/>
    <geom name="wall_s" type="box" pos="0 -3.9 0.4" size="4 0.1 0.4"/>
    <geom name="wall_e" type="box" pos="3.9 0 0.4" size="0.1 3.8 0.4"/>
    <geom name="wall_w" type="box" pos="-3.9 0 0.4" size="0.1 3.8 0.4"/>
    <body name="cubicle" pos="1 1 0">
      <attach model="cubicle_model" body="cubicle" prefix="cubicle/"/>
      <site name="event_source_desk" pos="0 0.85 0.76" size="0.1" group="4"/>
    </body>
    <site name="event_source_fixed" pos="-3 -2.5 0.05" size="0.1" group="4"/>
  </worldbody>

  <custom>
    <numeric name="event_source_desk/period_s" data="10"/>
    <numeric name="event_source_fixed/rate_per_s" data="0.05"/>
  </custom>
</mujoco>

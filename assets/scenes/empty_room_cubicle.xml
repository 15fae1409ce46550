<!--
  The paper's layout: an empty 15 m x 15 m room with a cubicle, an event source on the cubicle's
  desk (it moves with the cubicle) and one fixed in the world.
-->
<mujoco model="empty_room_cubicle">
  <include file="../house/empty_room.xml"/>

  <asset>
    <model name="cubicle_model" file="../cubicle/cubicle.xml"/>
  </asset>

  <worldbody>
    <body name="cubicle" pos="-3 3 0">
      <attach model="cubicle_model" body="cubicle" prefix="cubicle/"/>
      <site name="event_source_desk" pos="0 0.85 0.76" size="0.1" rgba="1 0.1 0.1 1" group="4"/>
    </body>
    <site name="event_source_fixed" pos="4 -3 0.05" size="0.1" rgba="1 0.1 0.1 1" group="4"/>
  </worldbody>

  <custom>
    <numeric name="event_source_desk/period_s" data="10"/>
    <numeric name="event_source_fixed/period_s" data="25"/>
  </custom>
</mujoco>

<!--
  The paper's control experiment: the same room and cubicle as empty_room_cubicle.xml, but both
  event sources are fixed in the world (one where the desk is in this layout); moving the cubicle
  leaves them in place.
-->
<mujoco model="empty_room_fixed_sources">
  <include file="../house/empty_room.xml"/>

  <asset>
    <model name="cubicle_model" file="../cubicle/cubicle.xml"/>
  </asset>

  <worldbody>
    <body name="cubicle" pos="-3 3 0">
      <attach model="cubicle_model" body="cubicle" prefix="cubicle/"/>
    </body>
    <site name="event_source_desk_spot" pos="-3 3.85 0.76" size="0.1" rgba="1 0.1 0.1 1" group="4"/>
    <site name="event_source_fixed" pos="4 -3 0.05" size="0.1" rgba="1 0.1 0.1 1" group="4"/>
  </worldbody>

  <custom>
    <numeric name="event_source_desk_spot/period_s" data="10"/>
    <numeric name="event_source_fixed/period_s" data="25"/>
  </custom>
</mujoco>

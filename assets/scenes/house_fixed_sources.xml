<!--
  The house's control experiment: the same house and cubicle as house_default.xml, but both
  event sources are fixed in the world (one where the desk is in that layout); moving the
  cubicle leaves them in place.
-->
<mujoco model="house_fixed_sources">
  <include file="../house/house.xml"/>

  <asset>
    <model name="cubicle_model" file="../cubicle/cubicle.xml"/>
  </asset>

  <worldbody>
    <body name="cubicle" pos="-7.5 7.5 0">
      <attach model="cubicle_model" body="cubicle" prefix="cubicle/"/>
    </body>
    <site name="event_source_desk_spot" pos="-7.5 8.35 0.76" size="0.1" rgba="1 0.1 0.1 1" group="4"/>
    <site name="event_source_fixed" pos="-3 12.5 0.05" size="0.1" rgba="1 0.1 0.1 1" group="4"/>
  </worldbody>

  <custom>
    <numeric name="event_source_desk_spot/period_s" data="10"/>
    <numeric name="event_source_fixed/rate_per_s" data="0.05"/>
  </custom>
</mujoco>

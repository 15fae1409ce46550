<!--
  The house with the cubicle in the middle of the open room, and the paper's two event sources:
  one on the cubicle's desk (it moves with the cubicle) and one fixed in the world.
-->
<mujoco model="house_default">
  <include file="../house/house.xml"/>

  <asset>
    <model name="cubicle_model" file="../cubicle/cubicle.xml"/>
  </asset>

  <worldbody>
    <body name="cubicle" pos="-7.5 7.5 0">
      <attach model="cubicle_model" body="cubicle" prefix="cubicle/"/>
      <site name="event_source_desk" pos="0 0.85 0.76" size="0.1" rgba="1 0.1 0.1 1" group="4"/>
    </body>
    <site name="event_source_fixed" pos="-3 12.5 0.05" size="0.1" rgba="1 0.1 0.1 1" group="4"/>
  </worldbody>

  <custom>
    <numeric name="event_source_desk/period_s" data="10"/>
    <numeric name="event_source_fixed/rate_per_s" data="0.05"/>
  </custom>
</mujoco>

<!-- The house with the cubicle at position b of the open room: centre (-4, 11) m, yaw 90 deg. -->
<mujoco model="house_cubicle_b">
  <include file="../house/house.xml"/>

  <asset>
    <model name="cubicle_model" file="../cubicle/cubicle.xml"/>
  </asset>

  <worldbody>
    <body name="cubicle" pos="-4 11 0" euler="0 0 90">
      <attach model="cubicle_model" body="cubicle" prefix="cubicle/"/>
    </body>
  </worldbody>
</mujoco>

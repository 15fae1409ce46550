<!-- The house with the cubicle at position d of the open room: centre (-4, 4) m, yaw 180 deg. -->
<mujoco model="house_cubicle_d">
  <include file="../house/house.xml"/>

  <asset>
    <model name="cubicle_model" file="../cubicle/cubicle.xml"/>
  </asset>

  <worldbody>
    <body name="cubicle" pos="-4 4 0" euler="0 0 180">
      <attach model="cubicle_model" body="cubicle" prefix="cubicle/"/>
    </body>
  </worldbody>
</mujoco>

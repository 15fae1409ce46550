<!-- The house with the cubicle at position a of the open room: centre (-11, 11) m, yaw 0 deg. -->
<mujoco model="house_cubicle_a">
  <include file="../house/house.xml"/>

  <asset>
    <model name="cubicle_model" file="../cubicle/cubicle.xml"/>
  </asset>

  <worldbody>
    <body name="cubicle" pos="-11 11 0" euler="0 0 0">
      <attach model="cubicle_model" body="cubicle" prefix="cubicle/"/>
    </body>
  </worldbody>
</mujoco>

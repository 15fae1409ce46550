<!-- The house with the cubicle at position c of the open room: centre (-11, 4) m, yaw -90 deg. -->
<mujoco model="house_cubicle_c">
  <include file="../house/house.xml"/>

  <asset>
    <model name="cubicle_model" file="../cubicle/cubicle.xml"/>
  </asset>

  <worldbody>
    <body name="cubicle" pos="-11 4 0" euler="0 0 -90">
      <attach model="cubicle_model" body="cubicle" prefix="cubicle/"/>
    </body>
  </worldbody>
</mujoco>

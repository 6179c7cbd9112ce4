<!-- sqt's swimmer: the Gymnasium Swimmer-v5 robot, written for sqt from the numbers in
     reference/environments.md §2.2 (three capsules of length 1 and radius 0.1 at density
     1000, a planar root, two hinges of ±100°, armature 0.1, gear 150, no contacts). The
     medium (density 4000, viscosity 0.1) is in swimmer.toml: the loader does not read
     <option density viscosity>. -->
<mujoco model="sqt-swimmer">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option integrator="RK4" timestep="0.01"/>
  <default>
    <joint armature="0.1"/>
    <geom type="capsule" contype="0" conaffinity="0" density="1000" size="0.1"/>
  </default>
  <worldbody>
    <body name="torso" pos="0 0 0">
      <joint name="slider1" type="slide" axis="1 0 0"/>
      <joint name="slider2" type="slide" axis="0 1 0"/>
      <joint name="free_body_rot" type="hinge" axis="0 0 1"/>
      <geom name="front" fromto="1.5 0 0 0.5 0 0"/>
      <body name="mid" pos="0.5 0 0">
        <joint name="motor1_rot" type="hinge" axis="0 0 1" limited="true" range="-100 100"/>
        <geom name="mid" fromto="0 0 0 -1 0 0"/>
        <body name="back" pos="-1 0 0">
          <joint name="motor2_rot" type="hinge" axis="0 0 1" limited="true" range="-100 100"/>
          <geom name="back" fromto="0 0 0 -1 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="motor1_rot" gear="150" ctrllimited="true" ctrlrange="-1 1"/>
    <motor joint="motor2_rot" gear="150" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>

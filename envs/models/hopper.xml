<!-- sqt's one-legged hopper: the Gymnasium Hopper-v5 robot, written for sqt from the
     numbers in reference/environments.md §2.2 (a capsule chain of density 1000, planar root,
     three hinges about -y with damping 1 and armature 1, motors of gear 200), and Hopper-v5's
     contact margin of 1 mm on every geom, the floor's included. MuJoCo adds the two geoms'
     margins of a contact, so a robot-floor contact starts 2 mm out, as in Gymnasium's file;
     without them one step from the same state differed from Gymnasium's by about 0.01 in the
     observation (docs/parity.md#the-whole-loop). rapier drops margins this small on the
     robot's geoms and takes the floor's as its contact skin. -->
<mujoco model="sqt-hopper">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option integrator="RK4" timestep="0.002"/>
  <default>
    <joint limited="true" damping="1" armature="1"/>
    <geom type="capsule" contype="1" conaffinity="1" condim="1" density="1000" friction="0.9" margin="0.001" solimp=".8 .8 .01" solref=".02 1"/>
  </default>
  <worldbody>
    <!-- MuJoCo's floor (rapier adds its own from the task file's [physics]; its loader makes no
         collider for a plane). -->
    <geom name="floor" type="plane" size="20 20 .125" condim="3" friction="1"/>
    <body name="torso" pos="0 0 1.25">
      <joint name="rootx" type="slide" axis="1 0 0" pos="0 0 -1.25" limited="false" damping="0" armature="0"/>
      <joint name="rootz" type="slide" axis="0 0 1" pos="0 0 -1.25" ref="1.25" limited="false" damping="0" armature="0"/>
      <joint name="rooty" type="hinge" axis="0 1 0" limited="false" damping="0" armature="0"/>
      <geom name="torso_geom" fromto="0 0 0.2 0 0 -0.2" size="0.05"/>
      <!-- hip at z 1.05 -->
      <body name="thigh" pos="0 0 -0.2">
        <joint name="thigh_joint" type="hinge" axis="0 -1 0" range="-150 0"/>
        <geom name="thigh_geom" fromto="0 0 0 0 0 -0.45" size="0.05"/>
        <!-- knee at z 0.6 -->
        <body name="leg" pos="0 0 -0.45">
          <joint name="leg_joint" type="hinge" axis="0 -1 0" range="-150 0"/>
          <geom name="leg_geom" fromto="0 0 0 0 0 -0.5" size="0.04"/>
          <!-- ankle at z 0.1; the foot reaches from x -0.13 to 0.26 -->
          <body name="foot" pos="0 0 -0.5">
            <joint name="foot_joint" type="hinge" axis="0 -1 0" range="-45 45"/>
            <geom name="foot_geom" fromto="-0.13 0 0 0.26 0 0" size="0.06" friction="2.0"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="thigh_joint" gear="200" ctrllimited="true" ctrlrange="-1 1"/>
    <motor joint="leg_joint" gear="200" ctrllimited="true" ctrlrange="-1 1"/>
    <motor joint="foot_joint" gear="200" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>

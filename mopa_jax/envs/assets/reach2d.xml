<!-- 2D Reach behind a wall: a task of mopa_jax (not in MoPA-RL), written for it with primitive geoms only.
     The arm is 2D Push's 4-link planar arm (0.1 m capsule links; MoPA-RL's pusher scene) with a sphere fingertip
     instead of the U-shaped pusher, every joint limited to +-3.0 rad (so it cannot swing round the far side of
     the wall), light armature and position servos with velocity feedback (kp 2, kv 0.6) (stable under implicitfast, see
     mopa_jax/envs/reach2d.py). One wall lies between the arm's straight start pose and the goal region.
     qpos layout (nq = 6): [0:4] joint0..3, [4:6] target_x/y. The target slide joints carry ref = body offset,
     so their qpos equal world x, y. -->
<mujoco model="mopa_reach2d">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option timestep="0.002" integrator="Euler" cone="pyramidal" solver="Newton" iterations="30" ls_iterations="10"
          tolerance="1e-6" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="640" offheight="640"/>
  </visual>
  <default>
    <joint armature="0.05" damping="0" limited="true" range="-3.0 3.0"/>
    <geom contype="0" conaffinity="0" friction="1 0.1 0.1"/>
    <position kp="2" kv="0.6" ctrllimited="false"/>
    <default class="link">
      <geom type="capsule" size="0.01" fromto="0 0 0 0.1 0 0" contype="1" conaffinity="1" rgba="0.0 0.4 0.6 1"/>
    </default>
    <default class="obstacle">
      <geom type="box" contype="1" conaffinity="0" rgba="0.55 0.25 0.07 1"/>
    </default>
  </default>
  <worldbody>
    <light directional="true" diffuse="0.7 0.7 0.7" dir="0 -0.5 -2" pos="0 0.5 2"/>
    <geom name="ground" type="plane" size="1 1 0.1" rgba="0.85 0.85 0.85 1"/>
    <camera name="top" pos="0.2 0.08 0.75" quat="1 0 0 0" fovy="45"/>
    <geom name="root" type="cylinder" size="0.011 0.025" pos="0 0 0.025" rgba="0.9 0.4 0.6 1"/>

    <body name="body0" pos="0 0 0.02">
      <joint name="joint0" type="hinge" axis="0 0 1"/>
      <geom name="link0" class="link"/>
      <body name="body1" pos="0.1 0 0">
        <joint name="joint1" type="hinge" axis="0 0 1"/>
        <geom name="link1" class="link"/>
        <body name="body2" pos="0.1 0 0">
          <joint name="joint2" type="hinge" axis="0 0 1"/>
          <geom name="link2" class="link"/>
          <body name="body3" pos="0.1 0 0">
            <joint name="joint3" type="hinge" axis="0 0 1"/>
            <geom name="link3" class="link"/>
            <body name="fingertip" pos="0.11 0 0">
              <site name="fingertip" size="0.005"/>
              <geom name="fingertip" type="sphere" size="0.015" contype="1" conaffinity="1" rgba="0.0 0.4 0.6 1"/>
            </body>
          </body>
        </body>
      </body>
    </body>

    <body name="target" pos="0.25 0.19 0.005">
      <joint name="target_x" type="slide" axis="1 0 0" range="-0.5 0.5" ref="0.25" armature="0"/>
      <joint name="target_y" type="slide" axis="0 1 0" range="-0.5 0.5" ref="0.19" armature="0"/>
      <geom name="target" type="cylinder" size="0.05 0.001" rgba="0.2 0.8 0.2 0.6" mass="0.001"/>
    </body>

    <geom name="wall" class="obstacle" pos="0.3 0.1 0.02" size="0.16 0.012 0.04"/>
  </worldbody>
  <actuator>
    <position name="joint0" joint="joint0"/>
    <position name="joint1" joint="joint1"/>
    <position name="joint2" joint="joint2"/>
    <position name="joint3" joint="joint3"/>
  </actuator>
</mujoco>

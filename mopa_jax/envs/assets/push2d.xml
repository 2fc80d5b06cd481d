<!-- 2D Push (MoPA-RL "PusherObstacle-v0"), written for mopa_jax with primitive geoms only.
     Dimensions follow the original scene (clvrai/mopa-rl, env/assets/xml/pusher_obstacle.xml); the ghost "goal"/"dummy" arms of the original are
     dropped (visual only), and the target disc is non-colliding (it never touched anything in the original).
     qpos layout (nq = 8): [0:4] joint0..3, [4:6] target_x/y, [6:8] box_x/y. Slide joints carry ref = body
     offset, so box/target qpos equal world x, y. -->
<mujoco model="mopa_push2d">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option timestep="0.01" integrator="implicitfast" cone="pyramidal" solver="Newton" iterations="30" ls_iterations="10"
          tolerance="1e-6" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="640" offheight="640"/>
  </visual>
  <default>
    <joint armature="1" damping="1" limited="true"/>
    <geom contype="0" conaffinity="0" friction="1 0.1 0.1"/>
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
    <camera name="top" pos="0 -0.05 1.15" quat="1 0 0 0" fovy="45"/>
    <geom name="root" type="cylinder" size="0.011 0.025" pos="0 0 0.025" rgba="0.9 0.4 0.6 1"/>

    <body name="body0" pos="0 0 0.02">
      <joint name="joint0" type="hinge" axis="0 0 1" limited="false"/>
      <geom name="link0" class="link"/>
      <body name="body1" pos="0.1 0 0">
        <joint name="joint1" type="hinge" axis="0 0 1" range="-3.0 3.0"/>
        <geom name="link1" class="link"/>
        <body name="body2" pos="0.1 0 0">
          <joint name="joint2" type="hinge" axis="0 0 1" range="-3.0 3.0"/>
          <geom name="link2" class="link"/>
          <body name="body3" pos="0.1 0 0">
            <joint name="joint3" type="hinge" axis="0 0 1" range="-3.0 3.0"/>
            <geom name="link3" class="link"/>
            <body name="fingertip" pos="0.11 0 0">
              <site name="fingertip" size="0.005"/>
              <geom name="fingertip0" class="link" fromto="0 -0.03 0 0 0.03 0"/>
              <geom name="fingertip1" class="link" fromto="0 -0.03 0 0.03 -0.03 0"/>
              <geom name="fingertip2" class="link" fromto="0 0.03 0 0.03 0.03 0"/>
            </body>
          </body>
        </body>
      </body>
    </body>

    <body name="target" pos="0.1 -0.1 0.005">
      <joint name="target_x" type="slide" axis="1 0 0" range="-0.4 0.4" ref="0.1" damping="0" armature="0"/>
      <joint name="target_y" type="slide" axis="0 1 0" range="-0.4 0.4" ref="-0.1" damping="0" armature="0"/>
      <geom name="target" type="cylinder" size="0.02 0.001" rgba="0.2 0.2 0.2 1" mass="0.001"/>
    </body>

    <body name="box" pos="0.1 -0.1 0.02">
      <joint name="box_x" type="slide" axis="1 0 0" range="-0.4 0.4" ref="0.1" damping="1" armature="0"/>
      <joint name="box_y" type="slide" axis="0 1 0" range="-0.4 0.4" ref="-0.1" damping="1" armature="0"/>
      <geom name="box" type="box" size="0.01 0.01 0.01" contype="1" conaffinity="1" friction="1 0.005 0.0001"
            rgba="0.2 0.9 0.2 1"/>
    </body>

    <geom name="obstacle1_geom" class="obstacle" pos="0.08 0.13 0.01" size="0.16 0.06 0.05"/>
    <geom name="obstacle2_geom" class="obstacle" pos="0.17 -0.11 0.01" size="0.02 0.03 0.05"/>
    <geom name="obstacle3_geom" class="obstacle" pos="-0.16 -0.35 0.01" size="0.08 0.08 0.05"/>
    <geom name="obstacle4_geom" class="obstacle" pos="-0.33 -0.10 0.01" size="0.06 0.12 0.05"/>
    <geom name="obstacle5_geom" class="obstacle" pos="-0.30 0.04 0.01" size="0.09 0.02 0.05"/>
    <geom name="obstacle6_geom" class="obstacle" pos="0.06 -0.22 0.01" size="0.02 0.01 0.05"/>
    <geom name="obstacle7_geom" class="obstacle" pos="-0.12 -0.12 0.01" size="0.01 0.01 0.05"/>
  </worldbody>
  <actuator>
    <velocity name="joint0" joint="joint0" kv="1" gear="10" ctrlrange="-1 1" ctrllimited="true"/>
    <velocity name="joint1" joint="joint1" kv="1" gear="10" ctrlrange="-1 1" ctrllimited="true"/>
    <velocity name="joint2" joint="joint2" kv="1" gear="10" ctrlrange="-1 1" ctrllimited="true"/>
    <velocity name="joint3" joint="joint3" kv="1" gear="10" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>

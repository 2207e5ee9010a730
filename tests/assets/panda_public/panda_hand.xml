<!--
  nsi_jax test fixture: a Franka-Panda-like arm laid out the way widely used public MJCF files
  are (the variant with the hand: two finger slide joints, a tendon, an equality constraint).
  Our own file: kinematics are the published modified-DH Panda frames (Franka FCI
  documentation), link inertials as in assets/panda/panda.xml (Gaz et al., RA-L 2019); the hand
  and finger inertials are round numbers. Structures under test: visual and collision mesh geoms
  (tiny tetrahedra in meshes/), `general` actuators (kp/kv in gainprm/biasprm, forcerange from
  the default classes, an 8th on the finger tendon), joint damping and armature from a default
  class, keyframe "home", NO site. Expected torque limits: the actuators' forcerange, 87 Nm
  (joints 1-4) and 12 Nm (5-7).
-->
<mujoco model="panda_hand">
  <compiler angle="radian" meshdir="meshes" autolimits="true"/>
  <option integrator="implicitfast"/>

  <default>
    <default class="panda">
      <joint armature="0.1" damping="1" axis="0 0 1"/>
      <general dyntype="none" biastype="affine" ctrlrange="-2.8973 2.8973" forcerange="-87 87"/>
      <default class="panda_small">
        <general forcerange="-12 12"/>
      </default>
      <default class="finger">
        <joint axis="0 1 0" type="slide" range="0 0.04" armature="0" damping="0.5"/>
      </default>
      <default class="visual">
        <geom type="mesh" contype="0" conaffinity="0" group="2"/>
      </default>
      <default class="collision">
        <geom type="mesh" group="3"/>
      </default>
      <default class="pad">
        <geom group="3" friction="1 0.005 0.0001"/>
      </default>
    </default>
  </default>

  <asset>
    <mesh name="link_v" file="link_visual.obj"/>
    <mesh name="link_c" file="link_collision.stl"/>
  </asset>

  <worldbody>
    <light name="top" pos="0 0 2" mode="trackcom"/>
    <geom name="floor" type="plane" size="2 2 0.05"/>
    <body name="link0" childclass="panda">
      <inertial pos="-0.041 0 0.05" mass="0.63" diaginertia="0.0032 0.0043 0.0045"/>
      <geom mesh="link_v" class="visual"/>
      <geom mesh="link_c" class="collision"/>
      <body name="link1" pos="0 0 0.333">
        <inertial pos="0.003875 0.002081 0" mass="4.970684" fullinertia="0.70337 0.70661 0.009117 -0.000139 0.006772 0.019169"/>
        <joint name="joint1" range="-2.8973 2.8973"/>
        <geom mesh="link_v" class="visual"/>
        <geom mesh="link_c" class="collision"/>
        <body name="link2" pos="0 0 0" quat="1 -1 0 0">
          <inertial pos="-0.003141 -0.02872 0.003495" mass="0.646926" fullinertia="0.007962 0.02811 0.025995 -0.003925 0.010254 0.000704"/>
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom mesh="link_v" class="visual"/>
          <geom mesh="link_c" class="collision"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0">
            <inertial pos="0.027518 0.039252 -0.066502" mass="3.228604" fullinertia="0.037242 0.036155 0.01083 -0.004761 -0.011396 -0.012805"/>
            <joint name="joint3" range="-2.8973 2.8973"/>
            <geom mesh="link_v" class="visual"/>
            <geom mesh="link_c" class="collision"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0">
              <inertial pos="-0.05317 0.104419 0.027454" mass="3.587895" fullinertia="0.025853 0.019552 0.028323 0.007796 -0.001332 0.008641"/>
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom mesh="link_v" class="visual"/>
              <geom mesh="link_c" class="collision"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0">
                <inertial pos="-0.011953 0.041065 -0.038437" mass="1.225946" fullinertia="0.035549 0.029474 0.008627 -0.002117 -0.004037 0.000229"/>
                <joint name="joint5" range="-2.8973 2.8973"/>
                <geom mesh="link_v" class="visual"/>
                <geom mesh="link_c" class="collision"/>
                <body name="link6" pos="0 0 0" quat="1 1 0 0">
                  <inertial pos="0.060149 -0.014117 -0.010517" mass="1.666555" fullinertia="0.001964 0.004354 0.005433 0.000109 -0.001158 0.000341"/>
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom mesh="link_v" class="visual"/>
                  <geom mesh="link_c" class="collision"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0">
                    <inertial pos="0.010517 -0.004252 0.061597" mass="0.735522" fullinertia="0.012516 0.010027 0.004815 -0.000428 -0.001196 -0.000741"/>
                    <joint name="joint7" range="-2.8973 2.8973"/>
                    <geom mesh="link_v" class="visual"/>
                    <geom mesh="link_c" class="collision"/>
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">
                      <inertial pos="0 0 0.03" mass="0.73" diaginertia="0.001 0.0025 0.0017"/>
                      <geom mesh="link_v" class="visual"/>
                      <geom mesh="link_c" class="collision"/>
                      <body name="left_finger" pos="0 0 0.0584">
                        <inertial pos="0 0 0" mass="0.015" diaginertia="2.375e-06 2.375e-06 7.5e-07"/>
                        <joint name="finger_joint1" class="finger"/>
                        <geom mesh="link_v" class="visual"/>
                        <geom type="box" size="0.01 0.005 0.02" pos="0 0.01 0.02" class="pad"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1">
                        <inertial pos="0 0 0" mass="0.015" diaginertia="2.375e-06 2.375e-06 7.5e-07"/>
                        <joint name="finger_joint2" class="finger"/>
                        <geom mesh="link_v" class="visual"/>
                        <geom type="box" size="0.01 0.005 0.02" pos="0 0.01 0.02" class="pad"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <tendon>
    <fixed name="split">
      <joint joint="finger_joint1" coef="0.5"/>
      <joint joint="finger_joint2" coef="0.5"/>
    </fixed>
  </tendon>

  <equality>
    <joint joint1="finger_joint1" joint2="finger_joint2" solimp="0.95 0.99 0.001" solref="0.005 1"/>
  </equality>

  <actuator>
    <general class="panda" name="actuator1" joint="joint1" gainprm="4500" biasprm="0 -4500 -450"/>
    <general class="panda" name="actuator2" joint="joint2" gainprm="4500" biasprm="0 -4500 -450"/>
    <general class="panda" name="actuator3" joint="joint3" gainprm="3500" biasprm="0 -3500 -350"/>
    <general class="panda" name="actuator4" joint="joint4" gainprm="3500" biasprm="0 -3500 -350"/>
    <general class="panda_small" name="actuator5" joint="joint5" gainprm="2000" biasprm="0 -2000 -200"/>
    <general class="panda_small" name="actuator6" joint="joint6" gainprm="2000" biasprm="0 -2000 -200"/>
    <general class="panda_small" name="actuator7" joint="joint7" gainprm="2000" biasprm="0 -2000 -200"/>
    <general class="panda" name="actuator8" tendon="split" forcerange="-100 100" ctrlrange="0 255"
             gainprm="0.01568627451 0 0" biasprm="0 -100 -10"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0 -0.785398 0 -2.356194 0 1.570796 0.785398 0.04 0.04" ctrl="0 -0.785398 0 -2.356194 0 1.570796 0.785398 255"/>
  </keyframe>
</mujoco>

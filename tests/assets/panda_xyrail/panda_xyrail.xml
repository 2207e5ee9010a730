<!--
  panda_xyrail: the Franka Emika Panda (assets/panda/panda.xml, identical link chain, inertials,
  limits, damping and armature; see that file for every source) on two orthogonal linear rails
  (an x-y gantry). Test fixture for nsi_jax: 9 DOF, 6-D task, redundancy r = 3. Built from
  tests/assets/panda_rail/panda_rail.xml by adding the y stage.

  DOF 0   "rail_x": slide joint along world x, range +-1 m, motor "force_rail_x" +-200 N.
          Carriage x: 10 kg plate, inertia of a uniform 0.4 x 0.3 x 0.06 m box,
          I = m (b^2 + c^2) / 12 -> (0.0780, 0.1363, 0.2083) kg m^2. Damping 1 N s/m.
  DOF 1   "rail_y": slide joint along world y, riding on carriage x, range +-1 m, motor
          "force_rail_y" +-200 N. Carriage y: 8 kg plate, uniform 0.3 x 0.3 x 0.04 m box,
          I = (0.0611, 0.0611, 0.1200) kg m^2. Damping 1 N s/m.
          (synthetic axes chosen for the test fixture; only the masses matter for pure
          translations). The Panda base (link 0) rides on carriage y; at qpos[0:2] = 0 the
          arm's frames are those of panda.xml, shifted by (q_x, q_y, 0) otherwise.
  DOFs 2-8 the Panda joints (modified DH, Gaz et al. 2019 inertials), unchanged.
  Keyframe "home" = [0, 0] + Panda q0.
-->
<mujoco model="panda_xyrail">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast"/>

  <default>
    <geom contype="0" conaffinity="0" group="1" rgba="0.95 0.95 0.95 1"/>
    <joint type="hinge" axis="0 0 1" pos="0 0 0"/>
    <default class="big">
      <joint damping="0.1" armature="0.1"/>
    </default>
    <default class="small">
      <joint damping="0.1" armature="0.05"/>
    </default>
    <default class="dark">
      <geom rgba="0.25 0.25 0.25 1"/>
    </default>
  </default>

  <worldbody>
    <!-- static rail (geometry only) -->
    <geom name="rail_beam" type="box" pos="0 0 -0.13" size="1.25 0.08 0.03" class="dark"/>

    <body name="carriage_x" pos="0 0 -0.04">
      <inertial pos="0 0 -0.03" mass="10" diaginertia="0.0780 0.1363 0.2083"/>
      <joint name="rail_x" type="slide" axis="1 0 0" range="-1 1" damping="1" armature="0"/>
      <geom name="carriage_x_plate" type="box" pos="0 0 -0.03" size="0.2 0.15 0.03"/>

    <body name="carriage_y" pos="0 0 0.04">
      <inertial pos="0 0 -0.02" mass="8" diaginertia="0.0611 0.0611 0.1200"/>
      <joint name="rail_y" type="slide" axis="0 1 0" range="-1 1" damping="1" armature="0"/>
      <geom name="carriage_y_plate" type="box" pos="0 0 -0.02" size="0.15 0.15 0.02"/>
      <!-- Panda link 0 (base) on the carriage; geometry only -->
      <geom name="link0_base" type="cylinder" fromto="0 0 0  0 0 0.14" size="0.09"/>
      <geom name="link0_foot" type="box" pos="-0.04 0 0.02" size="0.12 0.09 0.02" class="dark"/>

      <body name="link1" pos="0 0 0.333">
        <inertial pos="0.003875 0.002081 0" mass="4.970684"
                  fullinertia="0.70337 0.70661 0.009117 -0.000139 0.006772 0.019169"/>
        <joint name="joint1" class="big" range="-2.8973 2.8973"/>
        <geom name="link1_shaft" type="capsule" fromto="0 0 -0.19  0 0 -0.06" size="0.06"/>
        <geom name="link1_j2" type="cylinder" fromto="0 -0.06 0  0 0.06 0" size="0.06"/>

        <body name="link2" pos="0 0 0" quat="0.7071067811865476 -0.7071067811865476 0 0">
          <inertial pos="-0.003141 -0.02872 0.003495" mass="0.646926"
                    fullinertia="0.007962 0.02811 0.025995 -0.003925 0.010254 0.000704"/>
          <joint name="joint2" class="big" range="-1.7628 1.7628"/>
          <geom name="link2_j2" type="cylinder" fromto="0 0 -0.06  0 0 0.06" size="0.06"/>
          <geom name="link2_arm" type="capsule" fromto="0 0 0  0 -0.19 0" size="0.06"/>

          <body name="link3" pos="0 -0.316 0" quat="0.7071067811865476 0.7071067811865476 0 0">
            <inertial pos="0.027518 0.039252 -0.066502" mass="3.228604"
                      fullinertia="0.037242 0.036155 0.01083 -0.004761 -0.011396 -0.012805"/>
            <joint name="joint3" class="big" range="-2.8973 2.8973"/>
            <geom name="link3_arm" type="capsule" fromto="0 0 -0.13  0 0 0" size="0.06"/>
            <geom name="link3_elbow" type="capsule" fromto="0 0 0  0.0825 0 0" size="0.055"/>

            <body name="link4" pos="0.0825 0 0" quat="0.7071067811865476 0.7071067811865476 0 0">
              <inertial pos="-0.05317 0.104419 0.027454" mass="3.587895"
                        fullinertia="0.025853 0.019552 0.028323 0.007796 -0.001332 0.008641"/>
              <joint name="joint4" class="big" range="-3.0718 -0.0698"/>
              <geom name="link4_j4" type="cylinder" fromto="0 0 -0.06  0 0 0.06" size="0.06"
                    class="dark"/>
              <geom name="link4_arm" type="capsule" fromto="0 0 0  -0.0825 0.1 0" size="0.055"/>

              <body name="link5" pos="-0.0825 0.384 0"
                    quat="0.7071067811865476 -0.7071067811865476 0 0">
                <inertial pos="-0.011953 0.041065 -0.038437" mass="1.225946"
                          fullinertia="0.035549 0.029474 0.008627 -0.002117 -0.004037 0.000229"/>
                <joint name="joint5" class="small" range="-2.8973 2.8973"/>
                <geom name="link5_arm" type="capsule" fromto="0 0 -0.29  0 0 -0.05" size="0.05"/>
                <geom name="link5_rib" type="capsule" fromto="0 0.07 -0.26  0 0.07 -0.14"
                      size="0.035"/>
                <geom name="link5_j6" type="cylinder" fromto="0 -0.055 0  0 0.055 0" size="0.055"/>

                <body name="link6" pos="0 0 0" quat="0.7071067811865476 0.7071067811865476 0 0">
                  <inertial pos="0.060149 -0.014117 -0.010517" mass="1.666555"
                            fullinertia="0.001964 0.004354 0.005433 0.000109 -0.001158 0.000341"/>
                  <joint name="joint6" class="small" range="-0.0175 3.7525"/>
                  <geom name="link6_j6" type="cylinder" fromto="0 0 -0.05  0 0 0.05" size="0.055"/>
                  <geom name="link6_arm" type="capsule" fromto="0 0 0  0.088 0 0" size="0.045"/>

                  <body name="link7" pos="0.088 0 0" quat="0.7071067811865476 0.7071067811865476 0 0">
                    <inertial pos="0.010517 -0.004252 0.061597" mass="0.735522"
                              fullinertia="0.012516 0.010027 0.004815 -0.000428 -0.001196 -0.000741"/>
                    <joint name="joint7" class="small" range="-2.8973 2.8973"/>
                    <geom name="link7_body" type="cylinder" fromto="0 0 -0.03  0 0 0.09" size="0.045"
                          class="dark"/>
                    <geom name="link7_flange" type="cylinder" fromto="0 0 0.09  0 0 0.107"
                          size="0.032"/>
                    <!-- flange frame: d = 0.107 along z7, orientation of frame 7 -->
                    <site name="flange" pos="0 0 0.107" size="0.01" rgba="1 0.2 0.2 1"/>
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

  <actuator>
    <motor name="force_rail_x" joint="rail_x" gear="1" ctrllimited="true" ctrlrange="-200 200"/>
    <motor name="force_rail_y" joint="rail_y" gear="1" ctrllimited="true" ctrlrange="-200 200"/>
    <motor name="tau1" joint="joint1" gear="1" ctrllimited="true" ctrlrange="-87 87"/>
    <motor name="tau2" joint="joint2" gear="1" ctrllimited="true" ctrlrange="-87 87"/>
    <motor name="tau3" joint="joint3" gear="1" ctrllimited="true" ctrlrange="-87 87"/>
    <motor name="tau4" joint="joint4" gear="1" ctrllimited="true" ctrlrange="-87 87"/>
    <motor name="tau5" joint="joint5" gear="1" ctrllimited="true" ctrlrange="-12 12"/>
    <motor name="tau6" joint="joint6" gear="1" ctrllimited="true" ctrlrange="-12 12"/>
    <motor name="tau7" joint="joint7" gear="1" ctrllimited="true" ctrlrange="-12 12"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0 0 0 -0.785398 0 -2.356194 0 1.570796 0.785398"/>
  </keyframe>
</mujoco>

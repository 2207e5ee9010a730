<!--
  nsi_jax test fixture: a Kinova-Gen3-like 7-DOF arm laid out the way widely used public MJCF
  files are.
  Our own file: body frames follow Kinova's published Gen3 7-DOF kinematics (URDF joint origins);
  masses, centres of mass and inertias are approximate (diagonal inertias), chosen for the test.
  Structures under test: continuous joints 1, 3, 5, 7 (no range), `position` actuators with kp,
  kv and forcerange from default classes and a ctrlrange only on the limited joints, joint
  damping and armature, a `pinch_site` 0.2 m past the bracelet, capsule collision geoms.
  Expected torque limits: the actuators' forcerange, 39 Nm (joints 1-4) and 9 Nm (5-7).
-->
<mujoco model="gen3">
  <compiler angle="radian" autolimits="true"/>
  <option integrator="implicitfast"/>

  <default>
    <joint axis="0 0 1" damping="0.1" armature="0.1" range="-6.2832 6.2832"/>
    <default class="continuous">
      <joint armature="0.1"/>
    </default>
    <default class="large_actuator">
      <position kp="2000" kv="100" forcerange="-39 39"/>
    </default>
    <default class="small_actuator">
      <position kp="500" kv="50" forcerange="-9 9"/>
    </default>
  </default>

  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.05"/>
    <body name="base_link">
      <inertial pos="-0.000648 -0.000166 0.084487" mass="1.697" diaginertia="0.004622 0.004495 0.002079"/>
      <geom type="cylinder" size="0.05 0.08" pos="0 0 0.08"/>
      <body name="shoulder_link" pos="0 0 0.15643" quat="0 1 0 0">
        <inertial pos="-2.3e-05 -0.010364 -0.07336" mass="1.3773" diaginertia="0.00457 0.004831 0.001409"/>
        <joint name="joint_1" class="continuous" limited="false"/>
        <geom type="capsule" fromto="0 0 0 -2.3e-05 -0.010364 -0.07336" size="0.04"/>
        <body name="half_arm_1_link" pos="0 0.005375 -0.12838" quat="1 1 0 0">
          <inertial pos="-4.4e-05 -0.09958 -0.013278" mass="1.1636" diaginertia="0.011088 0.001072 0.011255"/>
          <joint name="joint_2" range="-2.41 2.41"/>
          <geom type="capsule" fromto="0 0 0 -4.4e-05 -0.09958 -0.013278" size="0.04"/>
          <body name="half_arm_2_link" pos="0 -0.21038 -0.006375" quat="1 -1 0 0">
            <inertial pos="-4.4e-05 -0.006641 -0.117892" mass="1.1636" diaginertia="0.010932 0.011127 0.001043"/>
            <joint name="joint_3" class="continuous" limited="false"/>
            <geom type="capsule" fromto="0 0 0 -4.4e-05 -0.006641 -0.117892" size="0.04"/>
            <body name="forearm_link" pos="0 0.006375 -0.21038" quat="1 1 0 0">
              <inertial pos="-1.8e-05 -0.075478 -0.015006" mass="0.9302" diaginertia="0.008147 0.000631 0.008316"/>
              <joint name="joint_4" range="-2.66 2.66"/>
              <geom type="capsule" fromto="0 0 0 -1.8e-05 -0.075478 -0.015006" size="0.04"/>
              <body name="spherical_wrist_1_link" pos="0 -0.20843 -0.006375" quat="1 -1 0 0">
                <inertial pos="1e-06 -0.009432 -0.063883" mass="0.6781" diaginertia="0.001596 0.001607 0.000399"/>
                <joint name="joint_5" class="continuous" limited="false"/>
                <geom type="capsule" fromto="0 0 0 1e-06 -0.009432 -0.063883" size="0.04"/>
                <body name="spherical_wrist_2_link" pos="0 0.00017505 -0.10593" quat="1 1 0 0">
                  <inertial pos="1e-06 -0.045483 -0.00965" mass="0.6781" diaginertia="0.001641 0.00041 0.001641"/>
                  <joint name="joint_6" range="-2.23 2.23"/>
                  <geom type="capsule" fromto="0 0 0 1e-06 -0.045483 -0.00965" size="0.04"/>
                  <body name="bracelet_link" pos="0 -0.10593 -0.00017505" quat="1 -1 0 0">
                    <inertial pos="-9.3e-05 0.000132 -0.022905" mass="0.5006" diaginertia="0.000587 0.000369 0.000609"/>
                    <joint name="joint_7" class="continuous" limited="false"/>
                    <geom type="capsule" fromto="0 0 0 -9.3e-05 0.000132 -0.022905" size="0.04"/>
                    <site name="pinch_site" pos="0 0 -0.2" quat="0 1 0 0" size="0.01"/>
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
    <position class="large_actuator" name="joint_1" joint="joint_1"/>
    <position class="large_actuator" name="joint_2" joint="joint_2" ctrlrange="-2.41 2.41"/>
    <position class="large_actuator" name="joint_3" joint="joint_3"/>
    <position class="large_actuator" name="joint_4" joint="joint_4" ctrlrange="-2.66 2.66"/>
    <position class="small_actuator" name="joint_5" joint="joint_5"/>
    <position class="small_actuator" name="joint_6" joint="joint_6" ctrlrange="-2.23 2.23"/>
    <position class="small_actuator" name="joint_7" joint="joint_7"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0 0.26179939 3.14159265 -2.26892803 0 0.95993109 1.57079633"
         ctrl="0 0.26179939 3.14159265 -2.26892803 0 0.95993109 1.57079633"/>
  </keyframe>
</mujoco>

# KUKA LBR iiwa 14 R820 robot metadata for nsi_jax (schema: see tests/test_assets.py).
name: iiwa14
description: "KUKA LBR iiwa 14 R820, 7 DOF, media flange only, capsule/cylinder geometry, modified-DH link frames, link inertials from Drake's iiwa14 model"
model: iiwa14.xml               # path relative to this yaml
ee_site: flange
q0_rad: [0.0, 0.5, 0.0, -1.2, 0.0, 0.9, 0.0]          # = keyframe "home" (elbow and wrist bent)
torque_limits_Nm: [320, 320, 176, 176, 110, 40, 40]    # = motor ctrlrange
# 85, 85, 100, 75, 130, 135, 135 deg/s
velocity_limits_rad_s: [1.4835298642, 1.4835298642, 1.7453292520, 1.3089969390, 2.2689280276, 2.3561944902, 2.3561944902]
# The arm's joint and flange frame names on the ROS side (as in the crisp_controllers demo
# configuration of the iiwa: joint_a1..a7, tool0); override with `nsi-jax export --joint-names`.
ros_joint_names: [joint_a1, joint_a2, joint_a3, joint_a4, joint_a5, joint_a6, joint_a7]
ros_ee_frame: tool0
gain_bounds:                    # KUKA Sunrise Cartesian impedance limits: 0-5000 N/m, 0-300 Nm/rad
  translational_stiffness_N_per_m: [0.0, 5000.0]
  rotational_stiffness_Nm_per_rad: [0.0, 300.0]
  nullspace_stiffness_Nm_per_rad: [0.0, 100.0]
sources:
  - "Kinematics: iiwa 14 R820 DH table d = (0.36, 0, 0.42, 0, 0.40, 0, 0.126) m, alpha = (-pi/2, pi/2, pi/2, -pi/2, -pi/2, pi/2, 0), a = 0 (KUKA LBR iiwa specification link lengths), written in modified-DH form"
  - "Joint position, velocity and torque limits: KUKA LBR iiwa 7 R800 / 14 R820 specification and brochure (axis data table)"
  - "Link masses, centres of mass and inertia tensors: Drake iiwa14 model (RobotLocomotion/drake, manipulation/models/iiwa_description/urdf/iiwa14_no_collision.urdf), re-expressed in the DH link frames; KUKA publishes no inertial data"
  - "Gain bounds: KUKA Sunrise.OS Cartesian impedance controller stiffness limits (translation 0-5000 N/m, rotation 0-300 Nm/rad); null-space 0-100 Nm/rad"
  - "Joint damping 0.1 N m s/rad and armature 0.1 / 0.05 kg m^2: simulation choices (not published), documented in iiwa14.xml"
  - "ROS names: utiasDSL/crisp_controllers_demos config/iiwa/controllers.yaml (joint_a1..a7, end_effector_frame tool0)"

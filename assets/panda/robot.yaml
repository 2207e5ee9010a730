# Franka Emika Panda robot metadata for nsi_jax (schema: see tests/test_assets.py).
name: panda
description: "Franka Emika Panda, 7 DOF, flange only (no hand), capsule/cylinder geometry, modified-DH link frames, link inertials from Gaz et al. (RA-L 2019)"
model: panda.xml                # path relative to this yaml
ee_site: flange
q0_rad: [0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398]   # = keyframe "home"
torque_limits_Nm: [87, 87, 87, 87, 12, 12, 12]                       # = motor ctrlrange
velocity_limits_rad_s: [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]
# The arm's joint and flange frame names on the ROS side (franka_description with arm_id
# "panda"); robot-side files key per-joint gains by them. An FR3 is fr3_joint1..7 / fr3_link8:
# override with `nsi-jax export --joint-prefix fr3_ --ee-frame fr3_link8`.
ros_joint_names: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
ros_ee_frame: panda_link8
gain_bounds:                    # tuning range (commonly quoted Franka limits; see sources)
  translational_stiffness_N_per_m: [10.0, 3000.0]
  rotational_stiffness_Nm_per_rad: [1.0, 300.0]
  nullspace_stiffness_Nm_per_rad: [0.0, 100.0]
sources:
  - "Kinematics (modified DH a, d, alpha; flange 0.107 m), joint position/velocity/torque limits: Franka Emika FCI documentation, 'Robot and interface specifications' (frankaemika.github.io/docs/control_parameters.html)"
  - "Link masses, centres of mass and inertia tensors: C. Gaz, M. Cognetti, A. Oliva, P. Robuffo Giordano, A. De Luca, 'Dynamic Identification of the Franka Emika Panda Robot With Retrieval of Feasible Parameters Using Penalty-Based Optimization', IEEE RA-L 4(4):4147-4154, 2019, doi:10.1109/LRA.2019.2931248, supplementary Tables VIII-IX (values also in github.com/marcocognetti/FrankaEmikaPandaDynModel)"
  - "Gain bounds: 10-3000 N/m and 1-300 Nm/rad are the Cartesian impedance limits often quoted for Franka arms; no primary Franka source was found (franka_ros2's example controller only refuses negative or non-finite values), so they are a tuning range, not a robot limit. Null space 0-100 Nm/rad: the franka_ros (ROS 1) compliance_param.cfg range"
  - "ROS names: franka_description (arm_id panda: panda_joint1..7, flange frame panda_link8)"
  - "Joint damping 0.1 N m s/rad and armature 0.1 / 0.05 kg m^2: simulation choices (not published), documented in panda.xml"

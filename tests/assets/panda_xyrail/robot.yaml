# Test fixture: Franka Emika Panda on two orthogonal linear rails (9 DOF, r = 3). Schema: see tests/test_assets.py.
name: panda_xyrail
description: "Franka Emika Panda on an x-y gantry (10 kg x carriage and 8 kg y carriage, each +-1 m, +-200 N), 9 DOF, r = 3; arm parameters as in assets/panda (Gaz et al. RA-L 2019)"
model: panda_xyrail.xml         # path relative to this yaml
ee_site: flange
# entries 0-1 are the rails (slide joints x, y): metres, N, m/s; entries 2-8 the Panda joints: rad, N m, rad/s
q0_rad: [0.0, 0.0, 0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398]   # = keyframe "home"
torque_limits_Nm: [200, 200, 87, 87, 87, 87, 12, 12, 12]                       # = motor ctrlrange
velocity_limits_rad_s: [1.0, 1.0, 2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]
gain_bounds:                    # tuning range, as the built-in panda
  translational_stiffness_N_per_m: [10.0, 3000.0]
  rotational_stiffness_Nm_per_rad: [1.0, 300.0]
  nullspace_stiffness_Nm_per_rad: [0.0, 100.0]
sources:
  - "Panda arm: as assets/panda/robot.yaml (Franka FCI documentation for kinematics and limits; Gaz et al., IEEE RA-L 4(4):4147-4154, 2019 for link inertials)"
  - "Rails: synthetic test axes (10 kg and 8 kg carriages, +-1 m, +-200 N, 1 m/s, damping 1 N s/m), chosen for the test fixture"

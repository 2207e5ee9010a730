# Test fixture: Franka Emika Panda on a linear rail (8 DOF, r = 2). Schema: see tests/test_assets.py.
name: panda_rail
description: "Franka Emika Panda on a 10 kg carriage sliding along world x (+-1 m, +-200 N), 8 DOF, r = 2; arm parameters as in assets/panda (Gaz et al. RA-L 2019)"
model: panda_rail.xml           # path relative to this yaml
ee_site: flange
# entry 0 is the rail (slide joint): metres, N, m/s; entries 1-7 the Panda joints: rad, N m, rad/s
q0_rad: [0.0, 0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398]   # = keyframe "home"
torque_limits_Nm: [200, 87, 87, 87, 87, 12, 12, 12]                       # = motor ctrlrange
velocity_limits_rad_s: [1.0, 2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]
gain_bounds:                    # tuning range, as the built-in panda
  translational_stiffness_N_per_m: [10.0, 3000.0]
  rotational_stiffness_Nm_per_rad: [1.0, 300.0]
  nullspace_stiffness_Nm_per_rad: [0.0, 100.0]
sources:
  - "Panda arm: as assets/panda/robot.yaml (Franka FCI documentation for kinematics and limits; Gaz et al., IEEE RA-L 4(4):4147-4154, 2019 for link inertials)"
  - "Rail: synthetic test axis (10 kg carriage, +-1 m, +-200 N, 1 m/s, damping 1 N s/m), chosen for the test fixture"

"""The robot-side controller families nsi_jax knows, named once (a leaf: imports nothing, so
the command line checks ``--for`` and ``--format`` before jax starts).

Each is a ROS 2 controller whose law :mod:`nsi_jax.files.families` simulates and whose parameter
file :mod:`nsi_jax.robot_formats` reads and writes.
"""

FAMILIES: tuple[str, ...] = ("franka_ros2", "crisp", "cartesian_impedance_controller")

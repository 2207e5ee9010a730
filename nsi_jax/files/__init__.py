"""Files we write and read: the canonical gains file (``gains_io``), simulate's reports (table,
CSV, figures), the robot-side controller families (their laws' options and names). The
robot-side YAML formats are :mod:`nsi_jax.robot_formats`. Imports the layers above.
"""

from .._lazy import submodules

__getattr__, __dir__ = submodules(__name__, ("families", "family_names", "gains_io", "report"))

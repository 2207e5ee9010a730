"""System identification from a robot log: payload, friction, damping, torque offset, delay.

- :mod:`~nsi_jax.identify.log`: :class:`RobotLog`, CSV reading and writing, the bad-log checks.
- :mod:`~nsi_jax.identify.unknowns`: what is fitted (:class:`Unknowns`), in the episode spec's
  parameterisation (payload at the flange, Coulomb friction with the engine's tanh, a scale on
  the model's joint damping, the delay in control steps) plus a per-joint torque offset.
- :mod:`~nsi_jax.identify.replay`: the recorded torques replayed in MJX on short windows
  restarted from the log (multiple shooting), vmapped over windows.
- :mod:`~nsi_jax.identify.fit`: Levenberg-Marquardt on the window residuals, the delay searched
  over a small range, uncertainty and identifiability from the Gauss-Newton curvature.
- :mod:`~nsi_jax.identify.synthetic`: :func:`make_log`, a log recorded by the episode engine
  from hidden parameters.
- :mod:`~nsi_jax.identify.outputs`: identified.yaml, identify.json, fit.png and the table.
- :mod:`~nsi_jax.identify.bag`: ROS 2 bag input (``rosbags``, the ``identify`` extra).
- :mod:`~nsi_jax.identify.names`: the names the command accepts (importable without numpy).

Imports :mod:`nsi_jax.simulation`, :mod:`nsi_jax.files` and the layers below them.
"""

from .._lazy import submodules

__getattr__, __dir__ = submodules(
    __name__,
    ("bag", "fit", "log", "names", "outputs", "replay", "synthetic", "unknowns"),
)

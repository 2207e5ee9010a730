"""``nsi-jax tune`` for the tests that interrupt a run between two checkpoints: SIGINT acts as
Ctrl-C in a terminal (the default handler, even when this process was started with SIGINT
ignored, as children of a background job are), and every gradient step is made slower by
``NSI_JAX_TEST_STEP_DELAY_S`` seconds (a sleep before it; the results are unchanged), so a
signal sent on seeing a checkpoint lands before the next one. Usage:
``python slow_tune.py tune ...``.
"""

from __future__ import annotations

import os
import signal
import time

from nsi_jax.cli import exit_now
from tuning import tuner
from tuning.cli import main

_DELAY_S = float(os.environ.get("NSI_JAX_TEST_STEP_DELAY_S", "0"))
_gradient = tuner.Tuner.gradient


def _slow_gradient(self, theta, step):
    time.sleep(_DELAY_S)  # a SIGINT here lands inside Tuner.run's loop, as at any step
    return _gradient(self, theta, step)


if __name__ == "__main__":
    # a process started with SIGINT ignored (inherited) never raises KeyboardInterrupt: the
    # test's SIGINT must act as a Ctrl-C does in a terminal
    signal.signal(signal.SIGINT, signal.default_int_handler)
    tuner.Tuner.gradient = _slow_gradient
    exit_now(main())

"""One process of tests/test_distributed.py: ``simulate`` and one tuning gradient step.

``python tests/distributed_worker.py OUT.npz CACHE_DIR [COORDINATOR NUM_PROCESSES PROCESS_ID]``

Without the last three it runs as one process; with them it joins a jax.distributed run first
(and only process 0 writes OUT.npz). The problem is test_tuning's (the default scenario on a
0.1 s horizon, pushes early), 4 episodes.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from pathlib import Path

import nsi_jax
from nsi_jax.runtime import distributed

N_EPISODES = 4  # simulate: 4 episodes in one chunk; the gradient: a minibatch of 4
SEED = 0


def episode_spec():
    """test_tuning's SPEC: the default tuning scenario on 0.1 s, the push early."""
    from tuning import objective as ob

    return ob.DEFAULT_SPEC.replace(
        timing=dataclasses.replace(ob.DEFAULT_SPEC.timing, duration_s=0.1),
        pushes=dataclasses.replace(
            ob.DEFAULT_SPEC.pushes,
            force_N=(20.0, 60.0),
            onset_s=(0.0, 0.03),
            duration_s=(0.02, 0.05),
        ),
    )


def _log(what: str) -> None:
    """A progress line on stderr (the test shows it when a process fails or hangs)."""
    print(f"[worker {os.getpid()}] {time.strftime('%H:%M:%S')} {what}", file=sys.stderr, flush=True)


def main(argv: list[str]) -> int:
    out, cache_dir = Path(argv[0]), Path(argv[1])
    if len(argv) > 2:
        distributed.initialize(
            distributed.ProcessSpec(argv[2], int(argv[3]), int(argv[4]), timeout_s=60.0)
        )
    import jax
    import numpy as np

    from nsi_jax.runtime import cache
    from nsi_jax.simulation import engine
    from tuning import objective as ob
    from tuning.params import Parameterization
    from tuning.tuner import Tuner, TuneSettings

    cache.enable(cache_dir)
    spec = episode_spec()
    robot = nsi_jax.load_robot("panda")
    gains = nsi_jax.Gains.default(robot)
    _log("robot loaded")
    res = engine.simulate(
        robot, gains, spec, jax.random.key(SEED), N_EPISODES, chunk_size=N_EPISODES
    )
    _log("simulated")
    problem = ob.make_problem(robot, Parameterization.for_robot(robot), spec)
    settings = TuneSettings(steps=1, batch=N_EPISODES, heldout=N_EPISODES, seed=SEED)
    tuner = Tuner(problem, settings)
    state = tuner.initial_state(problem.param.init_theta(gains))
    grad_out = tuner.gradient(state.theta, 0)
    grad = [np.asarray(g) for g in jax.tree.leaves(grad_out.grad)]
    _log("gradient")
    # where each program came from: "exported" (traced and written) or "loaded" (a warm run)
    sources = [
        engine.batch_program(robot, spec, nsi_jax.ControllerConfig(), 10, cache.program_dir()),
        engine.sample_program(robot, spec, cache.program_dir()),
        tuner.grad_program,
    ]
    _log("sources " + " ".join(f"{p.name}={p.last_source}" for p in sources))
    metrics = {f"metric_{k}": np.asarray(v) for k, v in res.metrics._asdict().items()}
    if distributed.is_writer():
        np.savez(
            out,
            loss=np.asarray(grad_out.loss),
            processes=np.int32(jax.process_count()),
            devices=np.int32(len(jax.devices())),
            q_init=res.episodes.q_init,
            **metrics,
            **{f"grad_{i:02d}": g for i, g in enumerate(grad)},
        )
    distributed.finish(True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

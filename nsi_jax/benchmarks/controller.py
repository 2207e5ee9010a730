"""Benchmark: batched controller cost next to a batched ``mjx.step``, one process.

``nsi-jax bench controller [--robot panda] [--batch 1024]``. Both sides are ``jit(vmap(...))``
over the same batch of random states near q0; the controller is timed on data whose position
and velocity stages are done (as inside the closed loop, where the step provides them), the
physics step is a full ``mjx.step``. Target from the issue: controller ≤ 25 % of a step.
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import nsi_jax
from nsi_jax.benchmarks._timing import time_call
from nsi_jax.plant import physics
from nsi_jax.plant._mjx import mjx


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="nsi-jax bench controller", description=__doc__)
    p.add_argument("--robot", default="panda")
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--repeats", type=int, default=10)
    a = p.parse_args(argv)
    robot = nsi_jax.load_robot(a.robot)
    m = robot.mjx_model
    rng = np.random.default_rng(0)
    q = jnp.asarray(robot.q0 + 0.1 * rng.standard_normal((a.batch, robot.n)), robot.dtype)
    qd = jnp.asarray(0.2 * rng.standard_normal((a.batch, robot.n)), robot.dtype)
    d = jax.vmap(lambda q, qd: robot.data_template.replace(qpos=q, qvel=qd))(q, qd)
    prepared = jax.jit(jax.vmap(lambda d: physics.prepare(m, d)))(d)
    target = nsi_jax.Target.hold(robot, robot.q0)
    base = nsi_jax.ControllerConfig()

    step = jax.jit(jax.vmap(lambda d: mjx.step(m, d).qpos))
    _, t_step = time_call(lambda: step(d), a.repeats)
    rows = [("mjx.step (physics, reference)", t_step)]
    variants = [
        ("law, defaults (dynamic P, cofactor Z, inertia-aware D)", base, "inertia"),
        ("law, unit-mass damping (2ξ√K)", base, "unit_mass"),
        ("law, kinematic projector", dataclasses.replace(base, projector="kinematic"), "inertia"),
        ("law, orthonormal basis (QR)", dataclasses.replace(base, basis="orthonormal"), "inertia"),
        ("law, partitioned basis", dataclasses.replace(base, basis="partitioned"), "inertia"),
        ("law + trajectory feedforward", dataclasses.replace(base, feedforward=True), "inertia"),
    ]
    for name, cfg, mode in variants:
        gains = nsi_jax.Gains.diagonal(robot.n, task_damping=mode, null_damping=mode)
        f = jax.jit(jax.vmap(lambda d, g=gains, c=cfg: nsi_jax.torque(robot, d, g, target, c)))
        _, t = time_call(lambda f=f: f(prepared), a.repeats)
        rows.append((name, t))
    print(f"robot={robot.name} batch={a.batch} devices={jax.devices()}")
    print(f"{'':<56}{'µs/env':>10}{'÷ mjx.step':>12}")
    for name, t in rows:
        print(f"{name:<56}{1e6 * t / a.batch:>10.2f}{t / t_step:>12.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

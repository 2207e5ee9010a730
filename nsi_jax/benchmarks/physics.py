"""Benchmark: batched raw ``mjx.step`` vs single-thread MuJoCo C ``mj_step``, one process.

``nsi-jax bench physics [--robot panda] [--batch 1024] [--steps 200]``. No controller: the state
starts at ``q0`` at rest and falls under gravity (``ctrl = 0``) in both engines. Prints env-steps
per second and the ratio.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import nsi_jax
from nsi_jax.benchmarks._timing import time_call
from nsi_jax.plant._mjx import mjx


def mujoco_c_steps_per_s(robot: nsi_jax.Robot, steps: int) -> float:
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = robot.q0
    mujoco.mj_forward(m, d)
    for _ in range(100):  # warm-up
        mujoco.mj_step(m, d)
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(m, d)
    return steps / (time.perf_counter() - t0)


def mjx_steps_per_s(robot: nsi_jax.Robot, batch: int, steps: int) -> tuple[float, float]:
    m = robot.mjx_model

    def rollout(qpos):
        d = robot.data_template.replace(qpos=qpos)

        def body(d, _):
            return mjx.step(m, d), None

        d, _ = jax.lax.scan(body, d, None, length=steps)
        return d.qpos

    f = jax.jit(jax.vmap(rollout))
    rng = np.random.default_rng(0)
    q = jnp.asarray(robot.q0 + 0.05 * rng.standard_normal((batch, robot.n)), robot.dtype)
    first, median = time_call(lambda: f(q), repeats=3)
    return batch * steps / median, first


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="nsi-jax bench physics", description=__doc__)
    p.add_argument("--robot", default="panda")
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--steps", type=int, default=200)
    a = p.parse_args(argv)
    robot = nsi_jax.load_robot(a.robot)
    c_rate = mujoco_c_steps_per_s(robot, 20000)
    rows = []
    for b in sorted({1, 64, a.batch}):
        rate, first = mjx_steps_per_s(robot, b, a.steps)
        rows.append((b, rate, first))
    print(f"robot={robot.name} n={robot.n} dt={robot.dt} s, {a.steps} steps per rollout")
    print(f"devices: {jax.devices()}  XLA flag in effect: {nsi_jax.flag_state()['in_effect']}")
    print(f"{'engine':<34}{'env-steps/s':>14}{'vs MuJoCo C':>14}{'compile+1st [s]':>17}")
    print(f"{'MuJoCo C mj_step, 1 thread':<34}{c_rate:>14,.0f}{1.0:>14.2f}{'-':>17}")
    for b, rate, first in rows:
        name = f"jit(vmap(scan(mjx.step))) b={b}"
        print(f"{name:<34}{rate:>14,.0f}{rate / c_rate:>14.2f}{first:>17.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

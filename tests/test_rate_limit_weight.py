"""The torque-rate limit weighed in the loss: the law reports the change it asked for before
the limiter, the metrics turn it into a smooth excess over RATE_LIMIT_KNEE of the limit, and
that excess has a gradient where the limited command has none (the limiter's clip)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import get_robot, random_states

import nsi_jax
from nsi_jax import ControllerConfig, ControllerState, Target
from nsi_jax.law.controller import law, rate_limit_step
from nsi_jax.simulation import metrics
from tuning import objective as obj

LIMITED = ControllerConfig(torque_rate_limit_Nm_per_s=1000.0, saturate=False)
FREE = ControllerConfig(saturate=False)


@pytest.fixture(scope="module")
def setup():
    """Panda terms at one random state, a target 5 cm off, the previous command zero: the
    law asks for tens of Nm in one step, far over the limiter's 1 Nm."""
    robot = get_robot("panda")
    q, qd = random_states(robot, 1, seed=5)
    d = nsi_jax.make_state(robot, jnp.asarray(q[0], robot.dtype), jnp.asarray(qd[0], robot.dtype))
    t = nsi_jax.terms(robot, d, with_jdot=False)
    target = Target.hold(robot, t.q)
    target = target._replace(
        p_world_ee=target.p_world_ee + jnp.array([0.05, 0.0, 0.0], robot.dtype)
    )
    return robot, t, target


@functools.partial(jax.jit, static_argnums=(0, 3))  # one compile per config, not op by op
def _step(robot, t, target, config, k_scale, prev):
    gains = nsi_jax.Gains.default(robot)
    gains = nsi_jax.Gains(gains.K_task * k_scale, gains.D_task, gains.K_null, gains.D_null)
    state = ControllerState.zeros(robot)._replace(tau_cmd=prev)
    return law(t, gains, target, config, robot.torque_limits, state, dt=1e-3)


@functools.partial(jax.jit, static_argnums=(0, 2))
def _excess(robot, state, config):
    """metrics.update's rate-limit excess of one step, alone."""
    n = robot.n
    acc = metrics.update(
        metrics.init(n, 0),
        jnp.int32(0),
        jnp.bool_(True),
        *(jnp.zeros(3),) * 2,
        jnp.zeros(n),
        jnp.zeros(n),
        jnp.zeros(n),
        jnp.bool_(False),
        0.001,
        jnp.zeros(0, jnp.int32),
        jnp.zeros(0, jnp.int32),
        dtau_requested=state.dtau_requested,
        rate_limit_step_Nm=rate_limit_step(config, 1e-3),
    )
    return acc.sum_rate_excess


def test_the_request_is_the_command_before_the_limiter(setup):
    robot, t, target = setup
    prev = jnp.full(robot.n, 0.3, robot.dtype)
    _, free = _step(robot, t, target, FREE, 1.0, prev)
    _, limited = _step(robot, t, target, LIMITED, 1.0, prev)
    # float32 law on the same terms: the same operations, so equal to rounding (1e-6 of ~10 Nm)
    np.testing.assert_allclose(limited.dtau_requested, free.tau_cmd - prev, rtol=1e-6, atol=1e-5)
    assert float(jnp.max(jnp.abs(limited.dtau_requested))) > 5.0  # far over the 1 Nm step
    assert float(jnp.max(jnp.abs(limited.tau_cmd - prev))) <= 1.0 + 1e-6


def test_the_excess_has_a_gradient_where_the_limited_command_has_none(setup):
    robot, t, target = setup
    prev = jnp.zeros(robot.n, robot.dtype)

    @jax.jit
    def limited_sum(k):
        return jnp.sum(_step(robot, t, target, LIMITED, k, prev)[1].tau_cmd)

    @jax.jit
    def excess(k):
        return _excess(robot, _step(robot, t, target, LIMITED, k, prev)[1], LIMITED)

    # every joint clipped at ±1 Nm: the limited command does not move with the stiffness
    assert float(jax.grad(limited_sum)(1.0)) == 0.0
    g = float(jax.grad(excess)(1.0))
    assert np.isfinite(g) and g > 0.0  # a stiffer task asks for more: the excess grows


def test_below_the_knee_nothing_is_weighed_and_the_gradient_is_zero_not_nan(setup):
    """A request under RATE_LIMIT_KNEE of the limit (here the command of the last step
    repeated: a zero request, the 'zero error' case) costs nothing, with a zero gradient."""
    robot, t, target = setup
    _, first = _step(robot, t, target, FREE, 1.0, jnp.zeros(robot.n, robot.dtype))

    @jax.jit
    def excess(k):
        state = _step(robot, t, target, LIMITED, k, first.tau_cmd)[1]
        return _excess(robot, state, LIMITED)

    assert float(excess(1.0)) == 0.0
    assert float(jax.grad(excess)(1.0)) == 0.0
    # without a rate limit there is no limit to weigh against
    assert float(_excess(robot, _step(robot, t, target, FREE, 1.0, first.tau_cmd)[1], FREE)) == 0


def test_the_loss_weighs_the_excess_by_w_rate_limit():
    m = metrics.EpisodeMetrics(*(jnp.zeros(()) for _ in metrics.EpisodeMetrics._fields))
    m = m._replace(rate_limit_excess=jnp.float32(0.02), completed_fraction=jnp.float32(1.0))
    for w in (0.0, 1000.0):
        terms = obj.episode_loss(m, obj.ObjectiveSpec(w_rate_limit=w), 0.2)
        assert float(terms.rate_limit) == pytest.approx(w * 0.02, rel=1e-6)
        assert float(terms.loss) == pytest.approx(w * 0.02, rel=1e-6)


def test_output_stages_run_in_the_robots_order(setup):
    """The controller's clamp, then its filter, then the robot's limiter: a crisp-like
    output (0.5 Nm clamp, filter 0.5) sends at most 0.25 Nm a step, which the 1 Nm limiter
    lets through, so nothing is weighed; with the filter alone the limiter clips the
    filtered change (not the filter the clipped one)."""
    robot, t, target = setup
    prev = jnp.zeros(robot.n, robot.dtype)
    crisp_like = ControllerConfig(
        torque_rate_limit_Nm_per_s=1000.0, max_delta_tau_Nm=0.5, torque_filter=0.5, saturate=False
    )
    _, s = _step(robot, t, target, crisp_like, 1.0, prev)
    assert float(jnp.max(jnp.abs(s.dtau_requested))) == pytest.approx(0.25, rel=1e-6)
    np.testing.assert_allclose(s.tau_cmd, s.dtau_requested, rtol=0, atol=1e-7)
    assert float(_excess(robot, s, crisp_like)) == 0.0
    _, free = _step(robot, t, target, FREE, 1.0, prev)
    filtered = ControllerConfig(
        torque_rate_limit_Nm_per_s=1000.0, torque_filter=0.1, saturate=False
    )
    _, f = _step(robot, t, target, filtered, 1.0, prev)
    want = np.clip(0.1 * np.asarray(free.tau_cmd), -1.0, 1.0)
    np.testing.assert_allclose(f.tau_cmd, want, rtol=1e-5, atol=1e-6)

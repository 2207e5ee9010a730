"""Levenberg-Marquardt on the window residuals; delay search; uncertainty; identifiability.

The cost is ``Σ_w ‖r_w(z)‖² + ‖z‖²``: the scaled residuals of the kept windows
(:func:`~nsi_jax.identify.replay.window_residuals`) and the N(0, 1) prior of the normalised
free parameters z (:mod:`~nsi_jax.identify.unknowns`). One jitted program gives, for a chunk of
windows, JᵀJ, each window's gradient J_wᵀ r_w and cost (``jax.jacfwd`` through the rollouts,
vmapped over windows); the P×P steps are solved on the host (Cholesky, float64).

Windows that the model cannot explain (an unlogged push, a contact) are rejected: after a fit,
a window whose cost exceeds ``reject_factor`` times the median is dropped with its two
neighbours, and the fit repeated.

The delay is an integer: every delay of the range is fitted on the same kept windows, and the
one of lowest cost wins.

Uncertainty: with s² = data cost / (residuals − parameters) (the noise level relative to the
scales), the posterior precision of z is H = JᵀJ / s² + I. A parameter whose curvature std
sqrt((H⁻¹)_ii) (a triangular solve, no inverse) exceeds ``identifiable_ratio`` of its prior
std is reported "not identifiable": the log, not the prior, must set it. The reported std is
the larger of that and the window-clustered (sandwich) std H⁻¹ (Σ_w g_w g_wᵀ / s⁴) H⁻¹, which
allows the residuals within a window to be correlated (they share the start state's noise).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from nsi_jax.errors import LogError
from nsi_jax.plant.robot import Robot
from nsi_jax.runtime.jit import program_builder, program_jit

from . import replay
from .log import RobotLog
from .replay import Scales, Windows
from .unknowns import Layout, Unknowns, layout


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """window_steps: steps per window; max_windows: windows used at most (spread over the
    log); chunk: windows per compiled call; max_iterations: LM iterations per fit;
    reject_factor: a window costing more than this times the median is dropped;
    identifiable_ratio: curvature std / prior std above which a parameter is not
    identifiable; scales: the residual scales."""

    window_steps: int = 50
    max_windows: int = 400
    chunk: int = 64
    max_iterations: int = 12
    reject_factor: float = 5.0
    identifiable_ratio: float = 0.5
    scales: Scales = Scales()


@dataclasses.dataclass(frozen=True)
class Identification:
    """The result of :func:`identify` (numpy, physical units).

    x, std: (P_all,) estimates and their std over the full layout (frozen: prior mean, std 0);
    status: per entry "identified", "not identifiable" or "frozen"; delay_steps: the delay
    chosen; delay_cost: cost of each delay tried; starts: window start samples; kept: which
    were used; rms_qdot_rad_s, rms_q_rad: residual RMS over the kept windows (and
    rms_qdot_prior_rad_s: at the prior mean); noise_ratio: s; iterations: LM iterations run.
    """

    layout: Layout
    x: np.ndarray
    std: np.ndarray
    status: tuple[str, ...]
    delay_steps: int
    delay_cost: dict[int, float]
    starts: np.ndarray
    kept: np.ndarray
    rms_qdot_rad_s: float
    rms_q_rad: float
    rms_qdot_prior_rad_s: float
    noise_ratio: float
    iterations: int
    window_steps: int
    dt_s: float

    def value(self, name: str) -> float:
        return float(self.x[self.layout.names.index(name)])


@program_builder(maxsize=8)
def programs(robot: Robot, dt_s: float, scales: Scales, free: tuple[int, ...]):
    """(normal equations, residuals) jitted programs for the free entries ``free``."""
    idx = np.asarray(free, np.int64)

    def residuals(z, mean, std, w: Windows):
        x = mean + jnp.zeros_like(mean).at[idx].set(std[idx] * z)
        return replay.window_residuals(robot, dt_s, scales, x, w)

    def normal(z, mean, std, w: Windows):
        f = lambda z_: (residuals(z_, mean, std, w),) * 2  # noqa: E731
        J, r = jax.jacfwd(f, has_aux=True)(z)  # (B, R, P), (B, R)
        g = jnp.einsum("brp,br->bp", J, r)
        return jnp.einsum("brp,brq->pq", J, J), g, jnp.sum(r * r, axis=1)

    return program_jit(normal), program_jit(residuals)


class _Problem:
    """The windows of one delay, in chunks, and the programs that evaluate them."""

    def __init__(self, robot, log: RobotLog, lay: Layout, options: FitOptions, starts, delay):
        self.lay, self.options = lay, options
        self.normal_fn, self.residual_fn = programs(
            robot, log.dt_s, options.scales, tuple(int(i) for i in lay.free)
        )
        tau = replay.applied_torque(robot, log, delay)
        w = replay.make_windows(log, tau, starts, options.window_steps)
        B = options.chunk
        pad = -len(starts) % B
        w = Windows(*(np.concatenate([a, np.repeat(a[:1], pad, 0)]) for a in w))
        self.count = len(starts)
        dtype = robot.dtype
        self.chunks = [
            Windows(*(jnp.asarray(a[i : i + B], dtype) for a in w)) for i in range(0, len(w.q0), B)
        ]
        self.mean = jnp.asarray(lay.mean, dtype)
        self.std = jnp.asarray(lay.std, dtype)
        self.dtype = dtype

    def _weighted(self, kept: np.ndarray):
        B = self.options.chunk
        k = np.concatenate([kept, np.zeros(-len(kept) % B, bool)]).astype(np.float64)
        return [
            c._replace(weight=jnp.asarray(k[i * B : (i + 1) * B], self.dtype))
            for i, c in enumerate(self.chunks)
        ]

    def normal(self, z, kept):
        zj = jnp.asarray(z, self.dtype)
        outs = [self.normal_fn(zj, self.mean, self.std, c) for c in self._weighted(kept)]
        H = sum(np.asarray(o[0], np.float64) for o in outs)
        G = np.concatenate([np.asarray(o[1], np.float64) for o in outs])[: self.count]
        cost = np.concatenate([np.asarray(o[2], np.float64) for o in outs])[: self.count]
        return H, G, cost

    def residuals(self, z, kept=None):
        kept = np.ones(self.count, bool) if kept is None else kept
        zj = jnp.asarray(z, self.dtype)
        r = [self.residual_fn(zj, self.mean, self.std, c) for c in self._weighted(kept)]
        return np.concatenate([np.asarray(a, np.float64) for a in r])[: self.count]

    def window_cost(self, z, kept=None):
        return np.sum(self.residuals(z, kept) ** 2, axis=1)


def _lm(problem: _Problem, z, kept, max_iterations: int, tol: float = 1e-4):
    """Levenberg-Marquardt from ``z`` on the ``kept`` windows; (z, total cost, iterations)."""
    lower = problem.lay.z_lower()
    H, G, cost_w = problem.normal(z, kept)
    cost = float(cost_w.sum() + z @ z)
    lam, it = 1e-3, 0
    while it < max_iterations:
        it += 1
        A = H + np.eye(len(z))
        g = G.sum(0) + z
        step = scipy.linalg.cho_solve(scipy.linalg.cho_factor(A + lam * np.diag(np.diag(A))), g)
        z_new = np.maximum(z - step, lower)
        cost_new = float(problem.window_cost(z_new, kept).sum() + z_new @ z_new)
        if cost_new < cost:
            done = cost - cost_new < tol * cost
            z, cost, lam = z_new, cost_new, max(lam / 3, 1e-7)
            if done:
                break
            H, G, cost_w = problem.normal(z, kept)
        else:
            lam *= 4
            if lam > 1e6:
                break
    return z, cost, it


def _reject(cost_w: np.ndarray, factor: float) -> np.ndarray:
    """Kept windows: cost within ``factor`` times the median, and so are both neighbours'
    (an unlogged push's weak start or tail leaks into the windows beside the one it hits)."""
    ok = cost_w <= factor * np.median(cost_w)
    return ok & np.concatenate([[True], ok[:-1]]) & np.concatenate([ok[1:], [True]])


def identify(
    robot: Robot, log: RobotLog, unknowns: Unknowns = Unknowns(), options: FitOptions = FitOptions()
) -> Identification:
    """Fit ``unknowns`` to ``log`` (checked, see :mod:`~nsi_jax.identify.log`)."""
    lay = layout(unknowns, robot.n)
    lo, hi = unknowns.delay_steps
    W = options.window_steps
    starts = replay.window_starts(len(log), W, max(hi, 2), options.max_windows)
    if len(starts) < 4:
        need = (4 * W + hi + 1) * log.dt_s
        raise LogError(
            f"log: {len(log) * log.dt_s:.3g} s is too short for 4 windows of {W} steps; "
            f"record at least {need:.3g} s"
        )
    problems = {d: _Problem(robot, log, lay, options, starts, d) for d in range(lo, hi + 1)}
    z = np.zeros(len(lay.free))
    kept = np.ones(len(starts), bool)
    first = problems[(lo + hi) // 2]
    rms_prior = _rms(first.residuals(z, kept), W, robot.n, options.scales)[0]
    iterations = 0
    for _ in range(2):  # fit, drop the windows the model cannot explain, fit again
        z, _, it = _lm(first, z, kept, options.max_iterations)
        iterations += it
        kept = _reject(first.window_cost(z), options.reject_factor)
    fits = {}
    for d, prob in problems.items():  # warm-started from the first fit: a few iterations
        zd, cost, it = _lm(prob, z, kept, max(3, options.max_iterations // 3))
        fits[d] = (zd, cost)
        iterations += it
    delay = min(fits, key=lambda d: fits[d][1])
    best = problems[delay]
    z = fits[delay][0]
    kept = _reject(best.window_cost(z), options.reject_factor)
    z, _, it = _lm(best, z, kept, options.max_iterations)
    iterations += it
    H, G, cost_w = best.normal(z, kept)
    std_z, curv_z, s = _uncertainty(
        H, G, float(cost_w[kept].sum()), int(kept.sum()) * W * 2 * robot.n
    )
    x = lay.x_of(z)
    std = np.zeros(lay.size)
    std[lay.free] = std_z * lay.std[lay.free]
    status = ["frozen"] * lay.size
    for k, i in enumerate(lay.free):
        status[i] = "identified" if curv_z[k] <= options.identifiable_ratio else "not identifiable"
    rms_qdot, rms_q = _rms(best.residuals(z, kept)[kept], W, robot.n, options.scales)
    return Identification(
        layout=lay,
        x=x,
        std=std,
        status=tuple(status),
        delay_steps=delay,
        delay_cost={d: c for d, (_, c) in fits.items()},
        starts=starts,
        kept=kept,
        rms_qdot_rad_s=rms_qdot,
        rms_q_rad=rms_q,
        rms_qdot_prior_rad_s=rms_prior,
        noise_ratio=s,
        iterations=iterations,
        window_steps=W,
        dt_s=log.dt_s,
    )


def _uncertainty(H: np.ndarray, G: np.ndarray, data_cost: float, residual_count: int):
    """(reported std, curvature std) of z and the noise ratio s (module docstring)."""
    P = H.shape[0]
    # floored: a noiseless log (zero residuals) gives a finite, tiny std, not 0 / 0
    s2 = max(data_cost / max(residual_count - P, 1), 1e-12)
    post = H / s2 + np.eye(P)
    L = np.linalg.cholesky(post)
    Linv = scipy.linalg.solve_triangular(L, np.eye(P), lower=True)  # triangular solve
    curv = np.sqrt(np.sum(Linv * Linv, axis=0))  # sqrt(diag(post⁻¹))
    A = scipy.linalg.cho_solve((L, True), G.T / s2)  # post⁻¹ g_w / s² for every window w
    sandwich = np.sqrt(np.sum(A * A, axis=1))
    return np.maximum(curv, sandwich), curv, float(np.sqrt(s2))


def _rms(r: np.ndarray, W: int, n: int, scales: Scales) -> tuple[float, float]:
    """RMS velocity [rad/s] and position [rad] residual of residual rows ``r``."""
    v = r[:, : W * n] * scales.qdot_rad_s
    p = r[:, W * n :] * scales.q_rad
    return float(np.sqrt(np.mean(v * v))), float(np.sqrt(np.mean(p * p)))


def predict(
    robot: Robot, log: RobotLog, result: Identification, windows: np.ndarray, chunk: int = 64
):
    """(t [s] (k, W), measured q̇ (k, W, n), predicted q̇ (k, W, n)) of the windows of index
    ``windows`` under the identified parameters."""
    lay, W, n = result.layout, result.window_steps, robot.n
    opts = FitOptions(window_steps=W, chunk=chunk)
    prob = _Problem(robot, log, lay, opts, result.starts[windows], result.delay_steps)
    z = (result.x - lay.mean)[lay.free] / lay.std[lay.free]
    r = prob.residuals(z)
    idx = result.starts[windows][:, None] + 1 + np.arange(W)[None, :]
    measured = log.qdot_rad_s[idx]
    predicted = measured + r[:, : W * n].reshape(-1, W, n) * opts.scales.qdot_rad_s
    return log.t_s[idx], measured, predicted

"""Levenberg-Marquardt on the window residuals; delay search; uncertainty; identifiability.

The cost is ``Σ_w (‖r_w(z, u_w)‖² + ‖u_w‖² / k²) + ‖z‖²``: the scaled residuals of the kept
windows (:func:`~nsi_jax.identify.replay.window_residuals`), each window's start offset u_w
(2n,) with a weak prior (``k = start_prior``: k residual scales), and the N(0, 1) prior of the
normalised free parameters z (:mod:`~nsi_jax.identify.unknowns`). One jitted program gives, for
a chunk of windows, the Jacobians in z and u_w (``jax.jacfwd`` through the rollouts, vmapped over
windows) and eliminates each window's u_w on the spot (a Schur complement per window, as in
bundle adjustment): the reduced normal matrix of z, each window's reduced gradient and cost, and
what the u_w step is given the z step. The P×P steps are solved on the host (Cholesky,
float64); every u_w takes its Gauss-Newton step with them.

Windows that the model cannot explain (an unlogged push, a contact) are rejected: after a fit,
a window whose cost exceeds ``reject_factor`` times the median is dropped with its two
neighbours, and the fit repeated.

The delay is an integer: each delay of the range is fitted on the same windows, and a window
counts in the comparison only where it is kept under every delay (a window rejected under one
delay alone would tilt the comparison towards that delay). The delay of lowest cost wins; every
delay whose cost is within ``delay_evidence`` (in units of s², a likelihood-ratio statistic)
is reported as plausible, and the delay is "identified" only when no other is.

Uncertainty: with s² = data cost / (residuals − parameters − start offsets) (the noise level
relative to the scales), the posterior precision of z is H = JᵀJ / s² + I with the start
offsets eliminated. A parameter whose curvature std sqrt((H⁻¹)_ii) (a triangular solve, no
inverse) exceeds ``identifiable_ratio`` of its prior std is reported "not identifiable": the
log, not the prior, must set it. The reported std is the larger of that and the
window-clustered (sandwich) std H⁻¹ (Σ_w g_w g_wᵀ / s⁴) H⁻¹, which allows the residuals within
a window to be correlated.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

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
    log); chunk: windows per compiled call at most (:func:`chunk_size`); max_iterations: LM
    iterations per fit;
    reject_factor: a window costing more than this times the median is dropped;
    identifiable_ratio: curvature std / prior std above which a parameter is not
    identifiable; start_prior: prior std of each window's start offset [residual scales];
    delay_evidence: cost difference [s²] within which another delay is plausible; scales: the
    residual scales."""

    window_steps: int = 50
    max_windows: int = 400
    chunk: int = 64
    max_iterations: int = 12
    reject_factor: float = 5.0
    identifiable_ratio: float = 0.5
    start_prior: float = 10.0
    delay_evidence: float = 10.0
    scales: Scales = Scales()


@dataclasses.dataclass(frozen=True)
class Identification:
    """The result of :func:`identify` (numpy, physical units).

    x, std: (P_all,) estimates and their std over the full layout (frozen: prior mean, std 0);
    status: per entry "identified", "not identifiable" or "frozen"; delay_steps: the delay
    chosen; delay_plausible: every delay the log cannot tell from it (itself included);
    delay_cost: cost of each delay tried over the windows all delays keep; starts: window start
    samples; start_offsets: (windows, 2n) each window's fitted start offset [residual scales];
    kept: which windows were used; rms_qdot_rad_s, rms_q_rad: residual RMS over the kept windows
    (and rms_qdot_prior_rad_s: at the prior mean, from the logged start samples); noise_ratio:
    s; iterations: LM iterations run.
    """

    layout: Layout
    x: np.ndarray
    std: np.ndarray
    status: tuple[str, ...]
    delay_steps: int
    delay_plausible: tuple[int, ...]
    delay_cost: dict[int, float]
    starts: np.ndarray
    start_offsets: np.ndarray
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

    @property
    def delay_status(self) -> str:
        return "identified" if len(self.delay_plausible) == 1 else "not identifiable"


class Reduced(NamedTuple):
    """One chunk's normal equations with the start offsets eliminated (B windows, P free
    parameters, S = 2n start entries): H (P, P) summed over windows; g (B, P) each window's
    reduced gradient; cost (B,) each window's cost (data and start prior); U_of_z (B, S, P)
    and u_step (B, S): the start offsets' Gauss-Newton step is −(u_step + U_of_z Δz)."""

    H: jax.Array
    g: jax.Array
    cost: jax.Array
    U_of_z: jax.Array
    u_step: jax.Array


def _eliminate_start(Jz, Ju, r, u, start_prior: float):
    """One window's reduced normal terms (module docstring): the Schur complement of its
    start block SᵀS + I/k² (2n × 2n, Cholesky)."""
    k2 = start_prior**2
    A = Ju.T @ Ju + jnp.eye(u.shape[0], dtype=Ju.dtype) / k2
    Hzu = Jz.T @ Ju
    factor = jax.scipy.linalg.cho_factor(A)
    U_of_z = jax.scipy.linalg.cho_solve(factor, Hzu.T)  # A⁻¹ H_uz (2n, P)
    u_step = jax.scipy.linalg.cho_solve(factor, Ju.T @ r + u / k2)  # A⁻¹ g_u
    H = Jz.T @ Jz - Hzu @ U_of_z
    g = Jz.T @ r - Hzu @ u_step
    return H, g, r @ r + u @ u / k2, U_of_z, u_step


@program_builder(maxsize=8)
def programs(robot: Robot, dt_s: float, scales: Scales, free: tuple[int, ...], start_prior: float):
    """(reduced normal equations, residuals) jitted programs for the free entries ``free``."""
    idx = np.asarray(free, np.int64)
    P = len(free)

    def physical(z, mean, std):
        return mean + jnp.zeros_like(mean).at[idx].set(std[idx] * z)

    def residuals(z, mean, std, u, w: Windows):
        return replay.window_residuals(robot, dt_s, scales, physical(z, mean, std), u, w)

    def normal(z, mean, std, u, w: Windows) -> Reduced:
        def one(u_b, q0, qd0, tau, q, qd, weight):
            def f(v):
                x = physical(v[:P], mean, std)
                r = replay.residuals_one(robot, dt_s, scales, x, v[P:], q0, qd0, tau, q, qd)
                r = r * jnp.sqrt(weight)
                return r, r

            J, r = jax.jacfwd(f, has_aux=True)(jnp.concatenate([z, u_b]))
            return _eliminate_start(J[:, :P], J[:, P:], r, u_b, start_prior)

        H, g, cost, U_of_z, u_step = jax.vmap(one)(u, *w)
        return Reduced(jnp.sum(H, axis=0), g, cost, U_of_z, u_step)

    return program_jit(normal), program_jit(residuals)


def chunk_size(windows: int, chunk: int) -> int:
    """Windows per compiled call for ``windows`` windows and at most ``chunk`` a call: the
    fewest calls, split evenly, so that padding (a repeated window, computed and weighted
    0) is less than one window per call: 23 windows run as one call of 23, not one of 64;
    400 as 7 calls of 58, not 7 of 64."""
    calls = -(-windows // chunk)
    return -(-windows // calls)


class _Problem:
    """The windows of one delay, in chunks of ``chunk`` windows (default: :func:`chunk_size`),
    and the programs that evaluate them. Start offsets ``U`` are (windows, 2n) host arrays."""

    def __init__(
        self, robot, log: RobotLog, lay: Layout, options: FitOptions, starts, delay, chunk=None
    ):
        self.lay, self.options = lay, options
        self.normal_fn, self.residual_fn = programs(
            robot, log.dt_s, options.scales, tuple(int(i) for i in lay.free), options.start_prior
        )
        tau = replay.applied_torque(robot, log, delay)
        w = replay.make_windows(log, tau, starts, options.window_steps)
        B = self.chunk = chunk or chunk_size(len(starts), options.chunk)
        pad = -len(starts) % B
        w = Windows(*(np.concatenate([a, np.repeat(a[:1], pad, 0)]) for a in w))
        self.count, self.n = len(starts), robot.n
        dtype = robot.dtype
        self.chunks = [
            Windows(*(jnp.asarray(a[i : i + B], dtype) for a in w)) for i in range(0, len(w.q0), B)
        ]
        self.mean = jnp.asarray(lay.mean, dtype)
        self.std = jnp.asarray(lay.std, dtype)
        self.dtype = dtype

    def _calls(self, z, U, kept):
        """(z, mean, std, u, windows) of each chunk, ``kept`` as the windows' weights."""
        B = self.chunk
        pad = -self.count % B
        k = np.concatenate([kept, np.zeros(pad, bool)]).astype(np.float64)
        U = np.concatenate([U, np.zeros((pad, U.shape[1]))])
        zj = jnp.asarray(z, self.dtype)
        for i, c in enumerate(self.chunks):
            sl = slice(i * B, (i + 1) * B)
            w = c._replace(weight=jnp.asarray(k[sl], self.dtype))
            yield zj, self.mean, self.std, jnp.asarray(U[sl], self.dtype), w

    def normal(self, z, U, kept) -> Reduced:
        """The reduced normal equations over all windows (numpy, float64)."""
        outs = [self.normal_fn(*a) for a in self._calls(z, U, kept)]
        H = sum(np.asarray(o.H, np.float64) for o in outs)
        rest = (
            np.concatenate([np.asarray(getattr(o, f), np.float64) for o in outs])[: self.count]
            for f in ("g", "cost", "U_of_z", "u_step")
        )
        return Reduced(H, *rest)

    def residuals(self, z, U, kept=None):
        kept = np.ones(self.count, bool) if kept is None else kept
        r = [self.residual_fn(*a) for a in self._calls(z, U, kept)]
        return np.concatenate([np.asarray(a, np.float64) for a in r])[: self.count]

    def window_cost(self, z, U, kept=None):
        """(windows,) data cost plus the start prior of each window."""
        k2 = self.options.start_prior**2
        return np.sum(self.residuals(z, U, kept) ** 2, axis=1) + np.sum(U * U, axis=1) / k2


class Fit(NamedTuple):
    z: np.ndarray
    U: np.ndarray
    cost: float
    iterations: int


def _lm(problem: _Problem, z, U, kept, max_iterations: int, tol: float = 1e-4) -> Fit:
    """Levenberg-Marquardt from ``(z, U)`` on the ``kept`` windows: damping on the z step,
    the start offsets' Gauss-Newton step given it."""
    lower = problem.lay.z_lower()
    red = problem.normal(z, U, kept)
    cost = float(red.cost[kept].sum() + z @ z)
    lam, it = 1e-3, 0
    while it < max_iterations:
        it += 1
        A = red.H + np.eye(len(z))
        g = red.g[kept].sum(0) + z
        step = scipy.linalg.cho_solve(scipy.linalg.cho_factor(A + lam * np.diag(np.diag(A))), g)
        z_new = np.maximum(z - step, lower)
        U_new = U - red.u_step - red.U_of_z @ (z_new - z)
        cost_new = float(problem.window_cost(z_new, U_new, kept)[kept].sum() + z_new @ z_new)
        if cost_new < cost:
            done = cost - cost_new < tol * cost
            z, U, cost, lam = z_new, U_new, cost_new, max(lam / 3, 1e-7)
            if done:
                break
            red = problem.normal(z, U, kept)
        else:
            lam *= 4
            if lam > 1e6:
                break
    return Fit(z, U, cost, it)


def _reject(cost_w: np.ndarray, factor: float) -> np.ndarray:
    """Kept windows: cost within ``factor`` times the median, and so are both neighbours'
    (an unlogged push's weak start or tail leaks into the windows beside the one it hits)."""
    ok = cost_w <= factor * np.median(cost_w)
    return ok & np.concatenate([[True], ok[:-1]]) & np.concatenate([ok[1:], [True]])


def _windows(log: RobotLog, unknowns: Unknowns, options: FitOptions) -> np.ndarray:
    """Window start samples; a typed error when fewer than 4 windows fit in the log."""
    hi = unknowns.delay_steps[1]
    W = options.window_steps
    starts = replay.window_starts(len(log), W, max(hi, 2), options.max_windows)
    if len(starts) < 4:
        need = (4 * W + hi + 1) * log.dt_s
        raise LogError(
            f"log: {len(log) * log.dt_s:.3g} s is too short for 4 windows of {W} steps; "
            f"record at least {need:.3g} s"
        )
    return starts


def _first_fit(problem: _Problem, P: int, S: int, options: FitOptions):
    """Fit at one delay from the prior, drop the windows the model cannot explain, fit again:
    (fit, kept, iterations)."""
    fit = Fit(np.zeros(P), np.zeros((problem.count, S)), np.inf, 0)
    kept = np.ones(problem.count, bool)
    iterations = 0
    for _ in range(2):
        fit = _lm(problem, fit.z, fit.U, kept, options.max_iterations)
        iterations += fit.iterations
        kept = _reject(problem.window_cost(fit.z, fit.U), options.reject_factor)
    return fit, kept, iterations


def _delay_search(problems: dict, start: Fit, kept, options: FitOptions):
    """Each delay refitted from ``start``; (fits, windows every delay keeps, costs over
    them, iterations)."""
    fits = {
        d: _lm(p, start.z, start.U, kept, max(3, options.max_iterations // 3))
        for d, p in problems.items()
    }
    common = kept.copy()
    per_window = {}
    for d, p in problems.items():
        per_window[d] = p.window_cost(fits[d].z, fits[d].U)
        common &= _reject(per_window[d], options.reject_factor)
    costs = {d: float(per_window[d][common].sum() + fits[d].z @ fits[d].z) for d in problems}
    return fits, common, costs, sum(f.iterations for f in fits.values())


def identify(
    robot: Robot, log: RobotLog, unknowns: Unknowns = Unknowns(), options: FitOptions = FitOptions()
) -> Identification:
    """Fit ``unknowns`` to ``log`` (checked, see :mod:`~nsi_jax.identify.log`)."""
    lay = layout(unknowns, robot.n)
    lo, hi = unknowns.delay_steps
    W, n, P = options.window_steps, robot.n, len(lay.free)
    starts = _windows(log, unknowns, options)
    problems = {d: _Problem(robot, log, lay, options, starts, d) for d in range(lo, hi + 1)}
    first = problems[(lo + hi) // 2]
    U0 = np.zeros((len(starts), 2 * n))
    rms_prior = _rms(first.residuals(np.zeros(P), U0), W, n, options.scales)[0]
    start, kept, iterations = _first_fit(first, P, 2 * n, options)
    fits, kept, costs, it = _delay_search(problems, start, kept, options)
    delay = min(costs, key=costs.get)
    best = problems[delay]
    fit = _lm(best, fits[delay].z, fits[delay].U, kept, options.max_iterations)
    iterations += it + fit.iterations
    red = best.normal(fit.z, fit.U, kept)
    # degrees of freedom: every kept window's residuals less its own start offsets
    dof = int(kept.sum()) * (W * 2 * n - 2 * n)
    std_z, curv_z, s = _uncertainty(red.H, red.g[kept], float(red.cost[kept].sum()), dof)
    plausible = tuple(d for d in costs if costs[d] - costs[delay] < options.delay_evidence * s * s)
    std = np.zeros(lay.size)
    std[lay.free] = std_z * lay.std[lay.free]
    status = ["frozen"] * lay.size
    for k, i in enumerate(lay.free):
        status[i] = "identified" if curv_z[k] <= options.identifiable_ratio else "not identifiable"
    rms_qdot, rms_q = _rms(best.residuals(fit.z, fit.U, kept)[kept], W, n, options.scales)
    return Identification(
        layout=lay,
        x=lay.x_of(fit.z),
        std=std,
        status=tuple(status),
        delay_steps=delay,
        delay_plausible=plausible,
        delay_cost=costs,
        starts=starts,
        start_offsets=fit.U,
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
    # in calls of the fit's size: its compiled residual program serves
    fit_chunk = chunk_size(len(result.starts), chunk)
    prob = _Problem(robot, log, lay, opts, result.starts[windows], result.delay_steps, fit_chunk)
    z = (result.x - lay.mean)[lay.free] / lay.std[lay.free]
    r = prob.residuals(z, result.start_offsets[windows])
    idx = result.starts[windows][:, None] + 1 + np.arange(W)[None, :]
    measured = log.qdot_rad_s[idx]
    predicted = measured + r[:, : W * n].reshape(-1, W, n) * opts.scales.qdot_rad_s
    return log.t_s[idx], measured, predicted

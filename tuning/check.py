"""``nsi-jax check``: re-simulate a gains file the way the robot will run it.

Three steps, each a small pure-ish function over host data:

1. :func:`load_source` reads a canonical file (``nsi_jax.files.gains_io``) or a robot-side one
   (``nsi_jax.robot_formats``) and gives the gains, the law the robot will run (our law, or a
   robot-side family's configuration from ``nsi_jax.files.families``) and the provenance recorded
   at tuning time (the canonical file's ``meta``, or the provenance line of an exported file).
2. :func:`heldout_setup` rebuilds the held-out disturbance set of that tuning run (spec,
   objective, seed, episode count from the provenance; the tuning defaults where absent), and
   :func:`evaluate` simulates it. :func:`compare` puts the new figures next to the recorded
   ones, with a tolerance from the per-episode spread (sampling noise).
3. :func:`margins`: robustness margins, the figures a person signs off before putting gains on
   a robot: the largest *extra* control delay [steps] and the largest payload [kg] at which no
   held-out episode diverges and the peak position error stays within ``peak_limit_m``.
   Found by bisection, which assumes the pass/fail outcome is monotone in delay and payload
   (more of either never helps an impedance loop on a held pose); both searches reuse ONE
   compiled episode program (its delay buffer sized for the largest delay searched) on the
   same held-out episodes with the delay shifted / the payload replaced.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from nsi_jax.errors import ConfigError
from nsi_jax.files.family_names import FAMILIES
from nsi_jax.law.controller import ControllerConfig
from nsi_jax.law.gains import Gains
from nsi_jax.plant.robot import Robot
from nsi_jax.robot_formats.provenance import read_provenance
from nsi_jax.simulation import engine
from nsi_jax.simulation.episodes import EpisodeSpec, SensingSpec

from . import objective as obj
from . import report
from .risk import parse_risk

FORMATS = ("canonical", *FAMILIES)


@dataclasses.dataclass(frozen=True)
class CheckSource:
    """What a file says the robot will run. family None: nsi_jax's own law."""

    path: Path
    fmt: str
    gains: Gains
    config: ControllerConfig
    family: str | None
    provenance: Mapping[str, Any]


@dataclasses.dataclass(frozen=True)
class HeldOut:
    """The held-out set of a tuning run."""

    spec: EpisodeSpec
    objective: obj.ObjectiveSpec
    risk: str
    seed: int
    episodes: int
    as_recorded: bool = True  # the very episodes of the tuning run's held-out evaluation


def load_source(path: str | Path, robot: Robot, fmt: str = "canonical") -> CheckSource:
    """Gains, law and provenance of ``path`` (``fmt``: one of :data:`FORMATS`)."""
    p = Path(path).expanduser()
    if fmt not in FORMATS:
        raise ConfigError(f"--format: unknown {fmt!r}; choose one of {', '.join(FORMATS)}")
    if fmt == "canonical":
        from nsi_jax.files.gains_io import canonical_family, gains_from_dict, read_yaml

        data = read_yaml(p)
        gains = gains_from_dict(data, robot, source=p)
        meta = data.get("meta") or {}
        meta = meta if isinstance(meta, dict) else {}
        family, options = canonical_family(meta)
        return CheckSource(p, fmt, gains, _family_law(family, options), family, dict(meta))
    from nsi_jax import robot_formats

    rsg = robot_formats.read(p, fmt, robot)  # file checks and messages are read()'s
    return CheckSource(
        p,
        fmt,
        rsg.gains,
        _family_law(rsg.family, rsg.options),
        rsg.family,
        read_provenance(p.read_text(encoding="utf-8")),
    )


def _family_law(family: str | None, options: Mapping[str, Any]) -> ControllerConfig:
    if family is None:
        return ControllerConfig()
    from nsi_jax.files.families import family_config

    return family_config(family, options)


def heldout_setup(
    provenance: Mapping[str, Any], episodes: int | None = None, seed: int | None = None
) -> HeldOut:
    """The recorded run's held-out set; ``episodes``/``seed`` override it."""
    check_provenance(provenance)
    spec = obj.DEFAULT_SPEC
    if provenance.get("spec"):
        try:
            spec = EpisodeSpec.from_dict(provenance["spec"])
        except ConfigError as e:
            raise ConfigError(f"provenance 'spec': {e}") from e
    objective = obj.ObjectiveSpec()
    if provenance.get("objective"):
        try:
            objective = obj.ObjectiveSpec.from_dict(provenance["objective"])
        except ConfigError as e:
            raise ConfigError(f"provenance 'objective': {e}") from e
    settings = provenance.get("settings") or {}
    from .tuner import TuneSettings  # the tuner's defaults and held-out seed rule

    tune = TuneSettings(seed=settings.get("seed") or 0)
    rec_seed = provenance.get("heldout_seed")
    rec_seed = tune.heldout_seed if rec_seed is None else rec_seed
    rec_episodes = settings.get("heldout") or tune.heldout
    seed = rec_seed if seed is None else seed
    episodes = rec_episodes if episodes is None else episodes
    if episodes < 1:
        raise ConfigError(f"--episodes: must be >= 1, got {episodes}")
    risk = str(provenance.get("risk", "mean"))
    parse_risk(risk)
    same = (int(seed), int(episodes)) == (int(rec_seed), rec_episodes)
    return HeldOut(spec, objective, risk, int(seed), int(episodes), same)


def check_provenance(provenance: Mapping[str, Any]) -> None:
    """The types of what :func:`heldout_setup` and :func:`compare` read of a tune's record
    (the canonical ``meta``); absent keys take the tuning defaults. ConfigError names the key."""

    def bad(key: str, what: str, v: Any) -> ConfigError:
        return ConfigError(
            f"provenance '{key}': expected {what}, got {v!r}; re-run the tune or remove the key"
        )

    def mapping(key: str, v: Any) -> Mapping:
        if v is not None and not isinstance(v, Mapping):
            raise bad(key, "a mapping", v)
        return v or {}

    def integer(key: str, v: Any) -> None:
        if v is not None and (isinstance(v, bool) or not isinstance(v, int)):
            raise bad(key, "an integer", v)

    mapping("spec", provenance.get("spec"))
    mapping("objective", provenance.get("objective"))
    settings = mapping("settings", provenance.get("settings"))
    for k in ("seed", "heldout"):
        integer(f"settings.{k}", settings.get(k))
    if settings.get("heldout") is not None and settings["heldout"] < 1:
        raise bad("settings.heldout", "a number of episodes >= 1", settings["heldout"])
    integer("heldout_seed", provenance.get("heldout_seed"))
    risk = provenance.get("risk")
    if risk is not None and not isinstance(risk, str):
        raise bad("risk", "a risk measure like 'mean' or 'cvar:0.1'", risk)
    heldout = mapping("heldout", provenance.get("heldout"))
    for side in ("before", "after"):
        for k, v in mapping(f"heldout.{side}", heldout.get(side)).items():
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
                raise bad(f"heldout.{side}.{k}", "a number", v)
            # a recorded figure may be NaN (e.g. no settling window: shown as n/a), not the loss
            if k == "loss" and v is not None and not math.isfinite(v):
                raise bad(f"heldout.{side}.{k}", "a finite number", v)


def _problem(robot: Robot, src: CheckSource, ho: HeldOut) -> obj.Problem:
    from .params import Parameterization

    return obj.make_problem(
        robot, Parameterization.for_robot(robot), ho.spec, ho.objective, src.config, ho.risk
    )


def evaluate(robot: Robot, src: CheckSource, ho: HeldOut, program_dir="auto"):
    """(summary dict of :func:`tuning.report.summary`, SimResult) on the held-out set."""
    res = engine.simulate(
        robot,
        src.gains,
        ho.spec,
        jax.random.key(ho.seed),
        ho.episodes,
        config=src.config,
        chunk_size=ho.episodes,
        program_dir=program_dir,
    )
    loss, terms = obj.heldout_loss(_problem(robot, src, ho), res.metrics)
    return report.summary(loss, res.metrics), res, np.asarray(terms.loss)


# (summary key, per-episode values from (metrics, losses) or None, kind)
_COMPARED = (
    ("loss", lambda m, L: L, "mean"),
    ("rms_pos_mm", lambda m, L: 1e3 * m.rms_pos_m, "mean"),
    ("peak_pos_mm", lambda m, L: 1e3 * m.peak_pos_m, "max"),
    ("rms_rot_deg", lambda m, L: np.rad2deg(m.rms_rot_rad), "mean"),
    ("peak_rot_deg", lambda m, L: np.rad2deg(m.peak_rot_rad), "max"),
    ("rms_null_rad", lambda m, L: m.rms_null_rad, "mean"),
    ("saturated_pct", lambda m, L: 100.0 * m.saturated_fraction, "mean"),
    ("diverged", lambda m, L: m.diverged.astype(np.float64), "count"),
)
PAIRED_RELATIVE_TOL = 0.01
"""On the very episodes of the recorded evaluation there is no sampling noise: figures may
differ by this fraction (float32 rounding across machines, XLA versions and device counts;
observed: identical on the same machine) before a warning."""
NOISE_SIGMAS = 3.0
"""A difference counts as real beyond this many standard errors of the difference of two
held-out means (√2 × the standard error of one, from the per-episode spread)."""
PEAK_RELATIVE_TOL = 0.10
"""Peaks (maxima over episodes) have no usable standard error; they may differ by this
fraction (plus the noise term of the per-episode peaks) before a warning."""


def compare(
    recorded: Mapping[str, Any],
    now: Mapping[str, Any],
    metrics,
    losses: np.ndarray,
    same_episodes: bool = True,
) -> list[dict[str, Any]]:
    """Rows (key, recorded, now, tolerance, ok) for every figure both sides have.

    ``same_episodes`` (the recorded held-out set itself): a paired comparison, tolerance
    ``PAIRED_RELATIVE_TOL`` of the recorded value (at least 0.5 for the diverged count).
    Otherwise sampling noise: mean figures ``NOISE_SIGMAS · √2 · std/√N`` of the per-episode values
    (non-diverged episodes, as the summary uses); peaks that plus ``PEAK_RELATIVE_TOL`` of the
    recorded peak; diverged counts ``NOISE_SIGMAS · √(2 N p (1 − p))``, at least 0.5.
    """
    m = jax.tree.map(np.asarray, metrics)
    ok_ep = ~m.diverged
    rows = []
    for key, values, kind in _COMPARED:
        rec, cur = recorded.get(key), now.get(key)
        if not isinstance(rec, (int, float)) or not isinstance(cur, (int, float)):
            continue
        v = np.asarray(values(m, losses), np.float64)
        if same_episodes:
            tol = 0.5 if kind == "count" else PAIRED_RELATIVE_TOL * abs(float(rec))
        elif kind == "count":
            n = max(v.size, 1)
            p = float(np.mean(v)) if v.size else 0.0
            tol = max(0.5, NOISE_SIGMAS * math.sqrt(2.0 * n * p * (1.0 - p)))
        else:
            v = v[ok_ep] if v.shape == ok_ep.shape else v
            v = v[np.isfinite(v)]
            se = float(np.std(v) / math.sqrt(v.size)) if v.size > 1 else 0.0
            tol = NOISE_SIGMAS * math.sqrt(2.0) * se
            if kind == "max":
                tol += PEAK_RELATIVE_TOL * abs(float(rec))
        tol = max(tol, 1e-6 * abs(float(rec)), 1e-12)
        diff = float(cur) - float(rec)
        ok = math.isfinite(diff) and abs(diff) <= tol
        rows.append({"key": key, "recorded": rec, "now": cur, "tolerance": tol, "ok": ok})
    return rows


def compare_table(rows: list[dict[str, Any]]) -> str:
    head = f"{'held-out':<16}{'recorded':>12}{'now':>12}{'± noise':>11}  status"
    lines = [head, "-" * len(head)]
    for r in rows:
        status = "ok" if r["ok"] else "DIFFERS"
        lines.append(
            f"{r['key']:<16}{report._fmt(r['recorded']):>12}{report._fmt(r['now']):>12}"
            f"{report._fmt(r['tolerance']):>11}  {status}"
        )
    return "\n".join(lines)


# ---- robustness margins ---------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MarginSettings:
    """peak_limit_m: the largest acceptable peak position error [m]; max_extra_delay_steps:
    search range of the extra delay [control steps]; max_payload_kg: search range of the
    payload [kg]; payload_resolution_kg: bisection stops at this bracket width."""

    peak_limit_m: float = 0.05
    max_extra_delay_steps: int = 20
    max_payload_kg: float = 5.0
    payload_resolution_kg: float = 0.05

    def __post_init__(self):
        if not (self.peak_limit_m > 0 and math.isfinite(self.peak_limit_m)):
            raise ConfigError(f"--peak-limit-mm: must be > 0, got {1e3 * self.peak_limit_m}")
        if self.max_extra_delay_steps < 0:
            raise ConfigError("--max-extra-delay: must be >= 0")
        if not (0 <= self.max_payload_kg < math.inf) or not self.payload_resolution_kg > 0:
            raise ConfigError(
                f"--max-payload-kg: must be a finite number >= 0 (resolution > 0), got "
                f"{self.max_payload_kg}"
            )


def stress_spec(spec: EpisodeSpec, settings: MarginSettings) -> EpisodeSpec:
    """The held-out spec with a delay buffer long enough for the largest delay searched (the
    only static part of the episode program that the margins change)."""
    s = spec.sensing
    lo, hi = s.delay_steps
    sensing = dataclasses.replace(s, delay_steps=(lo, hi + settings.max_extra_delay_steps))
    assert isinstance(sensing, SensingSpec)
    return dataclasses.replace(spec, sensing=sensing)


def _passes(metrics, peak_limit_m: float) -> bool:
    m = jax.tree.map(np.asarray, metrics)
    peak = np.where(m.diverged, np.inf, m.peak_pos_m)
    return bool(np.all(np.isfinite(peak)) and np.all(peak <= peak_limit_m))


def margins(
    robot: Robot,
    src: CheckSource,
    ho: HeldOut,
    settings: MarginSettings = MarginSettings(),
    program_dir="auto",
    decimate: int = 10,
) -> dict[str, Any]:
    """Largest extra delay and largest payload at which the held-out set still passes.

    Returns ``{"extra_delay_steps", "extra_delay_ms", "payload_kg", "nominal_passes",
    "peak_limit_mm", "evaluations", ...}``; a margin is ``None`` when even the nominal set
    fails, and carries ``*_at_search_limit: True`` when the whole search range passes.
    """
    from nsi_jax.runtime import cache

    pdir = cache.program_dir() if program_dir == "auto" else program_dir
    pdir = None if pdir is None else Path(pdir)
    spec = stress_spec(ho.spec, settings)
    program = engine.batch_program(robot, spec, src.config, decimate, pdir)
    base = engine.sample_program(robot, ho.spec, pdir)(
        jax.random.key(ho.seed), jnp.arange(ho.episodes)
    )
    counter = {"n": 0}

    def run(extra_delay: int = 0, payload_kg: float | None = None) -> bool:
        eps = base._replace(delay=base.delay + jnp.asarray(extra_delay, base.delay.dtype))
        if payload_kg is not None:
            eps = eps._replace(payload_mass=jnp.full_like(base.payload_mass, payload_kg))
        counter["n"] += 1
        return _passes(program(src.gains, eps).metrics, settings.peak_limit_m)

    dt_ms = 1e3 * ho.spec.timing.control_dt_s
    out: dict[str, Any] = {
        "peak_limit_mm": 1e3 * settings.peak_limit_m,
        "episodes": ho.episodes,
        "seed": ho.seed,
        "nominal_passes": run(),
    }
    if not out["nominal_passes"]:
        out.update(extra_delay_steps=None, extra_delay_ms=None, payload_kg=None)
        out["evaluations"] = counter["n"]
        return out
    d = _bisect_int(lambda k: run(extra_delay=k), settings.max_extra_delay_steps)
    out["extra_delay_steps"] = d
    out["extra_delay_ms"] = d * dt_ms
    out["extra_delay_at_search_limit"] = d == settings.max_extra_delay_steps
    w = _bisect_float(
        lambda x: run(payload_kg=x), settings.max_payload_kg, settings.payload_resolution_kg
    )
    out["payload_kg"] = w
    out["payload_at_search_limit"] = w >= settings.max_payload_kg
    out["evaluations"] = counter["n"]
    return out


def _bisect_int(passes, hi: int) -> int:
    """Largest k in [0, hi] with passes(k), given passes(0) and monotone outcomes."""
    if passes(hi):
        return hi
    lo = 0  # passes(lo), fails(hi)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if passes(mid) else (lo, mid)
    return lo


def _bisect_float(passes, hi: float, resolution: float) -> float:
    """Largest x in [0, hi] (to ``resolution``) with passes(x); 0 if passes(0) fails."""
    if not passes(0.0):
        return 0.0
    if passes(hi):
        return hi
    lo = 0.0
    while hi - lo > resolution:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if passes(mid) else (lo, mid)
    return lo


def margins_text(m: Mapping[str, Any]) -> str:
    """One line per margin, for the terminal and for an exported file's header."""
    lim = f"peak position error <= {m['peak_limit_mm']:g} mm, no divergence"
    if not m["nominal_passes"]:
        return f"robustness margins: the held-out set FAILS at nominal conditions ({lim})"
    plus = lambda flag: " (search limit)" if flag else ""  # noqa: E731
    return (
        f"robustness margins ({m['episodes']} held-out episodes, {lim}):\n"
        f"  extra delay  : {m['extra_delay_steps']} steps = {m['extra_delay_ms']:g} ms"
        f"{plus(m['extra_delay_at_search_limit'])}\n"
        f"  payload      : {m['payload_kg']:.2f} kg{plus(m['payload_at_search_limit'])}"
    )


def record_margins(src: CheckSource, robot: Robot, m: Mapping[str, Any]) -> None:
    """Rewrite the canonical file of ``src`` with ``meta.margins = m`` (atomic: the file is
    either the old one or the new one; gains and the rest of ``meta`` unchanged)."""
    from nsi_jax.files.gains_io import save_gains
    from nsi_jax.files.report import jsonable

    if src.fmt != "canonical":
        raise ConfigError("--record: only a canonical gains file can hold the margins")
    meta = dict(src.provenance)
    meta["margins"] = json.loads(json.dumps(jsonable(dict(m))))
    save_gains(src.path, src.gains, robot, overwrite=True, meta=meta)


# ---- what a lossy export costs ------------------------------------------------------------------


def conversion_cost(meta: Mapping[str, Any], rsg, robot: Robot) -> list[str]:
    """What converting tuned gains into a robot-side family costs, in simulation: the
    converted gains (``rsg``, a :class:`nsi_jax.robot_formats.RobotSideGains`) re-simulated
    under that family's law on the tune's held-out set (from the canonical file's ``meta``),
    beside the tuned figures recorded there. Lines for the export's header and stderr; none
    without a recorded held-out set (gains not from a tune)."""
    check_provenance(meta)
    recorded = (meta.get("heldout") or {}).get("after")
    if not isinstance(recorded, Mapping) or "loss" not in recorded:
        return []
    src = CheckSource(
        Path("."), rsg.family, rsg.gains, _family_law(rsg.family, rsg.options), rsg.family, meta
    )
    ho = heldout_setup(meta)
    now, _, _ = evaluate(robot, src, ho)

    def fig(d, k, unit, f="{:.3g}"):
        v = d.get(k)
        return "n/a" if v is None else f.format(v) + unit

    return [
        f"converted, re-simulated with {rsg.family}'s law on the tune's {ho.episodes} held-out "
        f"episodes: loss {now['loss']:.4g} vs tuned {recorded['loss']:.4g} "
        f"({now['loss'] / recorded['loss']:.2f}x)",
        f"  position RMS {fig(now, 'rms_pos_mm', ' mm')} vs {fig(recorded, 'rms_pos_mm', ' mm')},"
        f" peak {fig(now, 'peak_pos_mm', ' mm')} vs {fig(recorded, 'peak_pos_mm', ' mm')}; "
        f"rotation peak {fig(now, 'peak_rot_deg', ' deg')} vs "
        f"{fig(recorded, 'peak_rot_deg', ' deg')}; diverged {now['diverged']} vs "
        f"{recorded.get('diverged', 'n/a')}",
        f"  `nsi-jax tune --for {rsg.family}` tunes within what {rsg.family} holds (no "
        f"conversion; `--gains` of these gains refits from this projection); `nsi-jax check "
        f"--format {rsg.family}` re-simulates this file",
    ]

"""Gradient tuning: the gradient against central differences, a diverging episode, the interior
optimum of the default scenario, the tuner (loss goes down, resume is bit-exact) and the
``nsi-jax tune`` command (outputs, bad input, SIGINT / SIGKILL and resume).

Everything shares ONE small problem (4 episodes × 100 steps), so the reverse-mode gradient
program is compiled once per session (and through the serialized-program cache, once per
machine: the subprocess tests load it).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml
from conftest import (
    CACHE_ROOT,
    ROOT,
    TEST_XLA_FLAGS,
    short_tuning_settings,
    short_tuning_spec,
)

import nsi_jax
from nsi_jax.simulation import engine, loop
from nsi_jax.simulation.episodes import EpisodeSpec
from tuning import objective as ob
from tuning.params import Parameterization
from tuning.tuner import (
    CHECKPOINT,
    DeviceCountWarning,
    TuneInterrupted,
    Tuner,
    fingerprint,
    load_checkpoint,
    save_checkpoint,
)

SPEC = short_tuning_spec()
B = 4
SETTINGS = short_tuning_settings()


@pytest.fixture(scope="module", autouse=True)
def _caches(program_caches):
    """Serialized programs and XLA executables shared with the subprocess tests."""
    yield


@pytest.fixture(scope="module")
def problem():
    """On the robot object that the in-process commands below load (load_robot_cached): their
    tuners then run this file's gradient program instead of loading a copy (about 1 GB)."""
    from nsi_jax.cli import options

    robot = options.load_robot_cached("panda")
    return ob.make_problem(robot, Parameterization.for_robot(robot), SPEC)


@pytest.fixture(scope="module")
def tuner(problem):
    return Tuner(problem, SETTINGS)


@pytest.fixture(scope="module")
def theta0(problem, panda):
    return jax.tree.map(jnp.asarray, problem.param.init_theta(nsi_jax.Gains.default(panda)))


@pytest.fixture(scope="module")
def batch(tuner):
    return tuner.minibatch(0)


@pytest.fixture(scope="module")
def grad_at_start(tuner, theta0, batch):
    return tuner.minibatch_gradient(theta0, batch, jnp.ones(B, bool))


def _flat(tree) -> np.ndarray:
    return np.concatenate([np.ravel(np.asarray(x, np.float64)) for x in jax.tree.leaves(tree)])


def test_gradient_matches_central_differences(problem, theta0, batch, grad_at_start):
    """Directional derivatives of the float32 minibatch loss vs central differences of the
    forward program: along the gradient itself (relative error <= 1e-2, the issue's float32
    target; measured 1.1e-3) and along two random directions and the two largest coordinates
    (error <= 1e-2 of |grad|; measured <= 3.2e-3). h = 0.05 in θ units: float32 rounding in the
    100-step rollouts makes the loss noisy at ~1e-6 relative, which swamps smaller steps
    (h = 3e-3 gave 70 % errors on a direction with a small derivative). In float64 the same
    check agrees to ~1e-9 at h = 1e-4 (measured once; too slow to compile for the suite)."""
    loss = jax.jit(ob.loss_fn(problem))
    valid = jnp.ones(B, bool)
    assert np.isfinite(float(grad_at_start.loss)) and int(grad_at_start.nonfinite_episodes) == 0
    l0, _ = loss(theta0, batch, valid)
    np.testing.assert_allclose(float(l0), float(grad_at_start.loss), rtol=1e-5)
    flat_g = _flat(grad_at_start.grad)
    norm = np.linalg.norm(flat_g)
    assert norm > 0
    leaves, treedef = jax.tree.flatten(theta0)
    sizes = [x.size for x in leaves]
    rng = np.random.default_rng(0)
    directions = [flat_g / norm, rng.normal(size=flat_g.size), rng.normal(size=flat_g.size)]
    for i in np.argsort(-np.abs(flat_g))[:2]:
        directions.append(np.eye(flat_g.size)[i])
    h = 0.05
    for k, v in enumerate(directions):
        v = v / np.linalg.norm(v)
        parts = np.split(v, np.cumsum(sizes)[:-1])
        dv = jax.tree.unflatten(
            treedef, [p.reshape(x.shape) for p, x in zip(parts, leaves, strict=True)]
        )
        plus = jax.tree.map(lambda t, d: t + h * d.astype(t.dtype), theta0, dv)
        minus = jax.tree.map(lambda t, d: t - h * d.astype(t.dtype), theta0, dv)
        fd = (float(loss(plus, batch, valid)[0]) - float(loss(minus, batch, valid)[0])) / (2 * h)
        ad = float(flat_g @ v)
        print(f"directional derivative {k}: autodiff {ad:.6g}, central difference {fd:.6g}")
        if k == 0:
            assert abs(ad - fd) <= 1e-2 * abs(fd), (ad, fd)
        assert abs(ad - fd) <= 1e-2 * norm, (k, ad, fd)


def test_diverging_episode_keeps_the_gradient_finite(tuner, theta0, batch, grad_at_start):
    """One episode with a non-finite push (the plant goes NaN), one with a push that throws the
    arm beyond the divergence threshold, and (second batch) one with a NaN payload mass (NaN
    inertia from the first step): the minibatch loss and gradient stay finite and the diverged
    episodes are penalized. (The engine freezes a diverged episode at its last finite state;
    an episode whose own gradient still comes out non-finite is left out and counted in
    ``nonfinite_episodes``.)"""
    force = np.array(batch.push_force_world)
    force[0] = np.inf
    force[1] = 5e3 * np.sign(force[1] + 1e-9)
    bad = batch._replace(push_force_world=jnp.asarray(force))
    out = tuner.minibatch_gradient(theta0, bad, jnp.ones(B, bool))
    print("non-finite episode gradients:", int(out.nonfinite_episodes))
    assert np.isfinite(float(out.loss))
    assert np.all(np.isfinite(_flat(out.grad)))
    terms = out.terms
    assert float(terms.divergence[0]) > 0 and float(terms.divergence[1]) > 0
    assert float(terms.loss[1]) > float(terms.loss[2])
    assert float(out.loss) > float(grad_at_start.loss)

    mass = np.array(batch.payload_mass)
    mass[3] = np.nan
    out = tuner.minibatch_gradient(
        theta0, batch._replace(payload_mass=jnp.asarray(mass)), jnp.ones(B, bool)
    )
    print("NaN payload: non-finite episode gradients:", int(out.nonfinite_episodes))
    assert np.isfinite(float(out.loss)) and np.all(np.isfinite(_flat(out.grad)))
    assert float(out.terms.divergence[3]) > 0


def test_mean_and_cvar_share_one_gradient_program(problem, tuner, theta0, batch, grad_at_start):
    """A CVaR tuner of the same problem reuses the mean tuner's compiled gradient program (the
    same loaded program: no second compile or load), as does a tuner on a spec with other
    sampled ranges, and the CVaR tuner's minibatch loss
    and gradient are the mean over the worst ceil(α B) episodes of the per-episode ones
    (float32, 1e-6 relative: the same numbers summed in another order)."""
    cvar = dataclasses.replace(problem, risk=ob.parse_risk("cvar:0.5"))
    t_cvar = Tuner(cvar, SETTINGS)
    assert t_cvar.grad_program is tuner.grad_program  # the executable the mean tuner loaded
    assert t_cvar.grad_program.fn is tuner.grad_program.fn
    assert t_cvar.grad_program.key_parts == tuner.grad_program.key_parts
    assert fingerprint(cvar, SETTINGS) != fingerprint(problem, SETTINGS)  # checkpoints differ

    # a spec that differs only in the ranges the sampler reads (as identify writes them: the
    # payload and delay ranges centred on estimates) shares it too; its sampler and its
    # checkpoints are its own
    r, sensing = problem.spec.randomization, problem.spec.sensing
    assert r.payload_on and sensing.delay_steps[1] >= 1
    centred = problem.spec.replace(
        randomization=dataclasses.replace(r, payload_mass_kg=(0.66, 0.69), payload_com_m=0.03),
        sensing=dataclasses.replace(sensing, delay_steps=(1, sensing.delay_steps[1])),
    )
    identified = dataclasses.replace(problem, spec=centred)
    t_identified = Tuner(identified, SETTINGS)
    assert t_identified.grad_program is tuner.grad_program
    assert t_identified.grad_program.fn is tuner.grad_program.fn
    assert t_identified.grad_program.key_parts == tuner.grad_program.key_parts
    assert t_identified.sample.key_parts != tuner.sample.key_parts
    assert fingerprint(identified, SETTINGS) != fingerprint(problem, SETTINGS)

    per = tuner.grad_program(theta0, batch)
    losses = np.asarray(per.loss, np.float64)
    assert losses.shape == (B,) and len(set(losses.tolist())) == B  # no ties at this batch
    worst = np.argsort(-losses)[:2]
    out = t_cvar.minibatch_gradient(theta0, batch, jnp.ones(B, bool))
    np.testing.assert_allclose(float(out.loss), losses[worst].mean(), rtol=1e-6)
    want = np.concatenate(
        [np.asarray(g, np.float64)[worst].mean(0).ravel() for g in jax.tree.leaves(per.grad)]
    )
    got = np.concatenate([np.asarray(g, np.float64).ravel() for g in jax.tree.leaves(out.grad)])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6 * np.abs(want).max())
    # and the mean of the same per-episode values is the mean tuner's minibatch gradient
    np.testing.assert_allclose(float(grad_at_start.loss), losses.mean(), rtol=1e-6)


def test_reverse_mode_checkpoints_steps_while_their_carries_fit(problem, monkeypatch):
    """Reverse mode keeps one carry per step ("step") up to ob.STEP_CARRIES_MAX_BYTES, one per
    window beyond it ("window"); the default budget takes the benchmark's 256 x 1000-step
    gradient by steps."""
    stored = loop.carry_bytes(problem.robot, problem.spec) * problem.spec.timing.steps * B
    monkeypatch.setattr(ob, "STEP_CARRIES_MAX_BYTES", stored)
    assert ob.reverse_remat(problem, B) == "step"
    assert ob.reverse_remat(problem, B + 1) == "window"
    monkeypatch.undo()
    long = dataclasses.replace(
        problem, spec=problem.spec.replace(timing=dataclasses.replace(SPEC.timing, duration_s=1))
    )
    assert ob.reverse_remat(long, 256) == "step"
    assert ob.reverse_remat(long, 100_000) == "window"


@pytest.mark.heavy  # compiles a second gradient program: ~1.5 min
def test_window_checkpoints_give_the_same_gradient(
    problem, theta0, batch, grad_at_start, monkeypatch
):
    """The "window" checkpointing (taken when the per-step carries would not fit) computes the
    same minibatch gradient as the default "step" one: the same arithmetic, evaluated in
    another order of recomputations (float32: 1e-4 of the largest gradient; measured 2e-6 at
    64 x 300 steps)."""
    monkeypatch.setattr(ob, "STEP_CARRIES_MAX_BYTES", 0)
    assert ob.reverse_remat(problem, B) == "window"
    per = jax.jit(ob.episode_grads_fn(problem))(theta0, batch)
    out = ob.combine(per, jnp.ones(B, bool))
    np.testing.assert_allclose(float(out.loss), float(grad_at_start.loss), rtol=1e-6)
    got, want = _flat(out.grad), _flat(grad_at_start.grad)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-4 * np.abs(want).max())


def test_default_scenario_has_an_interior_optimum(panda):
    """Held-out loss over a stiffness scale (task and null stiffness × s, ξ = 1) on the default
    scenario is U-shaped: stiffer is not always better (the effort term from velocity noise
    through the damping, and delay, grow with stiffness). Measured (64 episodes): s = 1: 540,
    s = 8: 35, s = 15: 43. Here 16 episodes; the minimum must be strictly inside."""
    problem = ob.make_problem(panda, Parameterization.for_robot(panda), ob.DEFAULT_SPEC)
    losses = {}
    for s in (1.0, 4.0, 8.0, 15.0):
        g = nsi_jax.Gains.diagonal(7, translational=200 * s, rotational=10 * s, nullspace=10 * s)
        res = engine.simulate(panda, g, ob.DEFAULT_SPEC, jax.random.key(5), 16, chunk_size=16)
        losses[s] = ob.heldout_loss(problem, res.metrics)[0]
    print("held-out loss by stiffness scale:", losses)
    best = min(losses, key=losses.get)
    assert best not in (1.0, 15.0), losses
    assert losses[15.0] > 1.1 * losses[best] and losses[1.0] > 2.0 * losses[best]


def test_tuner_lowers_the_loss_and_resumes_bit_exactly(tuner, theta0, tmp_path):
    """Uninterrupted vs interrupted (Ctrl-C after step 3, a non-evaluation step) and resumed,
    and vs resumed from the step-2 checkpoint (as after SIGKILL between checkpoints): the
    same best θ and the same final θ, bit for bit."""
    full = tuner.run(tuner.initial_state(theta0))
    assert full.step == SETTINGS.steps and full.skipped == 0
    held = [h["heldout_loss"] for h in full.history if "heldout_loss" in h]
    assert held[0] == full.history[0]["heldout_loss"] and full.best_loss <= held[0]
    assert full.best_loss < held[0], held  # 4 steps at lr 0.3 already help

    ckpt = tmp_path / CHECKPOINT
    at_step2 = tmp_path / "at_step2.npz"

    def stop_at_3(state, entry):
        if entry["step"] == 2:
            at_step2.write_bytes(ckpt.read_bytes())
        if entry["step"] == 3:
            raise KeyboardInterrupt

    with pytest.raises(TuneInterrupted, match="after step 3"):
        tuner.run(tuner.initial_state(theta0), checkpoint=ckpt, on_step=stop_at_3)
    fp = fingerprint(tuner.problem, SETTINGS)
    template = tuner.initial_state(theta0)
    for path in (ckpt, at_step2):
        resumed = tuner.run(load_checkpoint(path, template, fp))
        for a, b in ((full.theta, resumed.theta), (full.best_theta, resumed.best_theta)):
            assert all(
                np.array_equal(np.asarray(x), np.asarray(y))
                for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
            )
        assert resumed.best_step == full.best_step and resumed.best_loss == full.best_loss


def test_first_step_computed_during_the_start_evaluation_equals_the_inline_step(
    tuner, theta0, monkeypatch
):
    """Step 1's gradient runs on a background thread while the start gains are evaluated (the
    gradient and episode programs compile at once), its program traced on the calling thread
    before either starts (two traces would share the interpreter lock); the θ after step 1
    is bit-identical to the update computed in line from tuner.gradient(θ0, 0), and a resumed
    run (step > 0) computes its gradients in line."""
    import threading

    from nsi_jax.runtime.program_cache import CachedProgram
    from tuning import tuner as tuner_module

    started, events = [], []

    class Counted(tuner_module._Background):
        def __init__(self, fn, name):
            started.append(name)
            events.append("background")
            super().__init__(fn, name)

    def trace_ahead(program, *args, _orig=CachedProgram.trace_ahead):
        events.append(f"trace_ahead {program.name} on {threading.current_thread().name}")
        return _orig(program, *args)

    def evaluate_start(self, state, _orig=Tuner._evaluate_start):
        events.append("evaluate")
        return _orig(self, state)

    monkeypatch.setattr(tuner_module, "_Background", Counted)
    monkeypatch.setattr(CachedProgram, "trace_ahead", trace_ahead)
    monkeypatch.setattr(Tuner, "_evaluate_start", evaluate_start)
    one = Tuner(tuner.problem, dataclasses.replace(SETTINGS, steps=1, eval_every=1))
    state = one.run(one.initial_state(theta0))
    assert started == ["nsi_jax-first-step"] and state.step == 1
    main = threading.main_thread().name
    assert events == [f"trace_ahead grad-panda on {main}", "background", "evaluate"], events
    start = one.initial_state(theta0)
    inline, _ = one._update(start.theta, start.opt_state, one.gradient(start.theta, 0).grad)
    assert all(
        np.array_equal(np.asarray(a), np.asarray(b))
        for a, b in zip(jax.tree.leaves(inline), jax.tree.leaves(state.theta), strict=True)
    )
    two = Tuner(tuner.problem, dataclasses.replace(SETTINGS, steps=2, eval_every=1))
    two.run(state)  # from step 1: no background step
    assert started == ["nsi_jax-first-step"]


def test_a_tuner_is_freed_with_its_last_reference(tuner, theta0):
    """A tuner that ran holds no reference cycle: it and its compiled programs go as soon as
    its last user drops it, not at the garbage collector's next pass (a command or notebook
    that tunes several times in one process would otherwise keep one gradient program of
    about 0.5 GB per finished run)."""
    import gc
    import weakref

    one = Tuner(tuner.problem, dataclasses.replace(SETTINGS, steps=1, eval_every=1))
    assert one.run(one.initial_state(theta0)).step == 1
    gc.collect()
    gc.disable()
    try:
        gone = weakref.ref(one)
        del one
        assert gone() is None
    finally:
        gc.enable()


_TWO_DEVICES = """
import dataclasses, glob, sys
import numpy as np
import nsi_jax, jax, jax.numpy as jnp
sys.path.insert(0, {tests!r})
from conftest import short_tuning_settings, short_tuning_spec
from tuning import objective as ob
from tuning.params import Parameterization
from tuning.tuner import CHECKPOINT, TuneInterrupted, Tuner, fingerprint, load_checkpoint
assert len(jax.devices()) == 2, jax.devices()
robot = nsi_jax.load_robot("panda")
problem = ob.make_problem(robot, Parameterization.for_robot(robot), short_tuning_spec())
settings = dataclasses.replace(short_tuning_settings(), batch=3, heldout=3)
tuner = Tuner(problem, settings, program_dir={pdir!r})
theta0 = jax.tree.map(jnp.asarray, problem.param.init_theta(nsi_jax.Gains.default(robot)))
flat = lambda t: np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(t)])
g = tuner.gradient(theta0, 0)
full = tuner.run(tuner.initial_state(theta0))
ckpt = {ckpt!r}
def stop_at_3(state, entry):
    if entry["step"] == 3:
        raise KeyboardInterrupt
try:
    tuner.run(tuner.initial_state(theta0), checkpoint=ckpt, on_step=stop_at_3)
except TuneInterrupted:
    pass
fp = fingerprint(problem, settings)
resumed = tuner.run(load_checkpoint(ckpt, tuner.initial_state(theta0), fp))
held = [h["heldout_loss"] for h in full.history if "heldout_loss" in h]
# the held-out set of unplaced start gains (as tune reports 'before') runs the program the
# evaluations of the replicated θ compiled
again, _ = tuner.evaluate(theta0)
n_episode_programs = len(glob.glob({pdir!r} + "/episodes-*"))
np.savez({out!r}, padded=tuner.layout.padded, loss=float(g.loss), grad=flat(g.grad),
         full=flat(full.theta), resumed=flat(resumed.theta), held=np.asarray(held),
         best=full.best_loss, skipped=full.skipped, again=again,
         n_episode_programs=n_episode_programs)
"""


def test_tuner_on_two_devices_pads_an_odd_batch(tuner, theta0, batch, tmp_path):
    """$NSI_JAX_CPU_DEVICES=2 in a fresh process: a batch of 3 episodes is padded to 4 (one per
    device pair) and masked, so its gradient equals this process's one-device gradient of the
    same 4 episodes with the 4th masked out; the tune runs (loss down) and resumes bit-exactly
    there too, and the held-out set runs one episode program for the start gains (on one
    device) and the tuner's replicated θ. Tolerance: each device computes 2 episodes instead
    of 4 side by side and the episode sum is reduced across devices, so float32 rounding
    differs (rtol 1e-4 of max |g|)."""
    out, ckpt = tmp_path / "two.npz", tmp_path / CHECKPOINT
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["XLA_FLAGS"] = TEST_XLA_FLAGS  # the suite's, without its device count
    env["NSI_JAX_CPU_DEVICES"] = "2"
    env["NSI_JAX_CACHE_DIR"] = str(CACHE_ROOT)
    code = _TWO_DEVICES.format(
        tests=str(ROOT / "tests"), out=str(out), ckpt=str(ckpt), pdir=str(tmp_path / "programs")
    )
    p = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=1200
    )
    assert p.returncode == 0, p.stderr[-3000:]
    z = np.load(out)
    assert int(z["padded"]) == 4
    one = tuner.minibatch_gradient(theta0, batch, jnp.arange(B) < 3)
    g1 = _flat(one.grad)
    np.testing.assert_allclose(z["grad"], g1, rtol=0, atol=1e-4 * np.max(np.abs(g1)))
    np.testing.assert_allclose(float(z["loss"]), float(one.loss), rtol=1e-5)
    assert int(z["skipped"]) == 0 and float(z["best"]) < float(z["held"][0])
    assert np.array_equal(z["full"], z["resumed"])
    # one episode program for gains on one device and replicated gains, same held-out loss
    assert int(z["n_episode_programs"]) == 1
    assert float(z["again"]) == float(z["held"][0])


def test_resume_on_another_device_count_warns(tuner, theta0, tmp_path):
    """A checkpoint records its device count; resuming it on another count still works (the
    same θ comes back) but warns that the bits will differ and how to get them back."""
    state = tuner.initial_state(theta0)
    path = save_checkpoint(tmp_path / CHECKPOINT, state, fingerprint(tuner.problem, SETTINGS))
    with np.load(path) as z:
        arrays = dict(z)
    meta = json.loads(bytes(arrays["meta_json"]).decode())
    assert meta["devices"] == len(jax.devices())
    fp = fingerprint(tuner.problem, SETTINGS)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeviceCountWarning)
        load_checkpoint(path, state, fp)  # same count: silent
    meta["devices"] = len(jax.devices()) + 2
    arrays["meta_json"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(path, **arrays)
    with pytest.warns(DeviceCountWarning, match=f"NSI_JAX_CPU_DEVICES={meta['devices']}"):
        resumed = load_checkpoint(path, state, fp)
    assert np.array_equal(_flat(resumed.theta), _flat(state.theta))


def test_checkpoint_of_another_setting_is_refused(tuner, theta0, tmp_path):
    state = tuner.initial_state(theta0)
    path = save_checkpoint(tmp_path / CHECKPOINT, state, fingerprint(tuner.problem, SETTINGS))
    other = dataclasses.replace(SETTINGS, batch=8)
    with pytest.raises(nsi_jax.ConfigError, match="another robot or setting.*settings.batch"):
        load_checkpoint(path, state, fingerprint(tuner.problem, other))
    path.write_bytes(b"garbage")
    with pytest.raises(nsi_jax.ConfigError, match="cannot read checkpoint"):
        load_checkpoint(path, state, fingerprint(tuner.problem, SETTINGS))


# -- the command ---------------------------------------------------------------------------

TUNE = [
    "tune",
    "--steps",
    "6",
    "--batch",
    str(B),
    "--heldout",
    "4",
    "--eval-every",
    "2",
    "--lr",
    "0.3",
    "--no-progress",
]


def _spec_file(tmp_path: Path) -> str:
    p = tmp_path / "spec.yaml"
    p.write_text(yaml.safe_dump(SPEC.to_dict()))
    return str(p)


def _cmd(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "tuning.cli", *args]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["NSI_JAX_CACHE_DIR"] = str(CACHE_ROOT)
    return env


def _run(args, timeout=900) -> subprocess.CompletedProcess:
    return subprocess.run(
        _cmd(args), env=_env(), capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


def _kill_after_checkpoint(args, sig, min_step: int, timeout=900) -> int:
    """Start a tune, send ``sig`` once its checkpoint records >= min_step steps.

    The tune runs through tests/slow_tune.py: it restores the default SIGINT handler (the
    suite started as a background job of a non-interactive shell, ``.ci/run &``, hands its
    children SIGINT ignored: the run then finished with exit 0 instead of 130) and sleeps
    0.5 s before each gradient step, so each signal lands inside the loop with >= 1 s to spare
    before the next checkpoint (eval every 2 steps) however fast the steps are; results are
    unchanged."""
    out = Path(args[args.index("--out") + 1])
    env = dict(_env(), NSI_JAX_TEST_STEP_DELAY_S="0.5")
    p = subprocess.Popen(
        [sys.executable, str(Path(__file__).with_name("slow_tune.py")), *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=ROOT,
    )
    t0 = time.time()
    stdout = stderr = b""
    try:
        while p.poll() is None and time.time() - t0 < timeout:
            ck = out / CHECKPOINT
            if ck.exists():
                try:
                    with np.load(ck) as z:
                        step = json.loads(bytes(z["meta_json"]).decode())["step"]
                except Exception:
                    step = -1
                if step >= min_step:
                    p.send_signal(sig)
                    break
            time.sleep(0.05)
        stdout, stderr = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    expected = 130 if sig == signal.SIGINT else -sig
    if p.returncode != expected:  # say what the child saw (for a failure's message)
        print(f"tune child exited {p.returncode}; stdout: {stdout[-2000:]!r}")
        print(f"stderr: {stderr[-2000:]!r}")
    return p.returncode


def test_tune_command_outputs_and_resume_byte_identical(tmp_path):
    """The whole command at a small size; then a run stopped by SIGINT (exit 130, checkpoint),
    resumed, stopped again by SIGKILL (between checkpoints) and resumed with --resume writes the
    same gains.yaml, byte for byte."""
    spec = _spec_file(tmp_path)
    a = tmp_path / "a"
    p = _run([*TUNE, "--spec", spec, "--out", str(a)])
    assert p.returncode == 0, p.stderr[-3000:]
    for name in ("gains.yaml", "metrics.json", "loss.png", "before_after.png", CHECKPOINT):
        assert (a / name).is_file(), name
    doc = json.loads((a / "metrics.json").read_text())
    before, after = doc["heldout"]["before"], doc["heldout"]["after"]
    assert after["loss"] <= before["loss"]
    for key in ("rms_pos_mm", "peak_pos_mm", "rms_rot_deg", "peak_rot_deg", "diverged"):
        assert key in before and key in after
    gains = yaml.safe_load((a / "gains.yaml").read_text())
    assert gains["meta"]["heldout"]["after"]["loss"] == after["loss"]
    assert gains["meta"]["settings"]["steps"] == 6
    assert "held-out loss" in p.stdout

    # one run, interrupted twice: SIGINT once the step-0 checkpoint exists (mid-run: before or
    # during step 1; exit 130, checkpoint written), resumed; that resumed run SIGKILLed once
    # the step-2 checkpoint exists (between the checkpoints of steps 2 and 4), resumed again
    out = tmp_path / "interrupted"
    args = [*TUNE, "--spec", spec, "--out", str(out)]
    assert _kill_after_checkpoint(args, signal.SIGINT, 0) == 130
    assert not (out / "gains.yaml").exists()
    assert _kill_after_checkpoint([*args, "--resume"], signal.SIGKILL, 2) == -signal.SIGKILL
    assert not (out / "gains.yaml").exists()
    p = _run([*args, "--resume"])
    assert p.returncode == 0, p.stderr[-3000:]
    assert (out / "gains.yaml").read_bytes() == (a / "gains.yaml").read_bytes()


def test_tune_interrupted_outside_the_steps_says_how_to_resume(tmp_path, monkeypatch, capsys):
    """Ctrl-C while the start gains are evaluated (before step 1) and while the final held-out
    evaluations run (after the last step): exit 130, a checkpoint, no gains.yaml, and a
    message with the command that resumes; resuming both gives the uninterrupted run's
    gains.yaml, byte for byte. (In process, the held-out evaluation raising KeyboardInterrupt
    at a chosen call.)"""
    from tuning import cli

    monkeypatch.setenv("NSI_JAX_CACHE_DIR", str(CACHE_ROOT))
    real = Tuner.evaluate
    calls = {"n": 0, "fail_at": -1}

    def evaluate(self, theta):
        calls["n"] += 1
        if calls["n"] == calls["fail_at"]:
            raise KeyboardInterrupt
        return real(self, theta)

    monkeypatch.setattr(Tuner, "evaluate", evaluate)
    spec = _spec_file(tmp_path)
    ref = tmp_path / "ref"
    assert cli.main([*TUNE, "--spec", spec, "--out", str(ref)]) == 0
    assert "gradient=reverse (checkpoint per step)" in capsys.readouterr().out  # small batch
    out = tmp_path / "out"
    args = [*TUNE, "--spec", spec, "--out", str(out)]
    capsys.readouterr()
    calls.update(n=0, fail_at=1)  # the start point, inside Tuner.run
    assert cli.main(args) == 130
    err = capsys.readouterr().err
    assert "interrupted before step 1" in err and "--resume" in err, err
    assert (out / CHECKPOINT).is_file() and not (out / "gains.yaml").exists()
    calls.update(n=0, fail_at=5)  # start, steps 2, 4, 6 (--eval-every 2), then the "before"
    assert cli.main([*args, "--resume"]) == 130
    err = capsys.readouterr().err
    assert "interrupted after the last step" in err and "--resume" in err, err
    assert not (out / "gains.yaml").exists()
    calls.update(n=0, fail_at=-1)
    assert cli.main([*args, "--resume"]) == 0
    assert (out / "gains.yaml").read_bytes() == (ref / "gains.yaml").read_bytes()


def test_tune_into_writes_what_the_command_writes(tmp_path, monkeypatch):
    """``tuning.run.tune_into`` (what a notebook calls) given the job of a command line writes
    the command's gains.yaml, byte for byte: the command is those steps plus its checks and
    messages. (In process; the same robot object, so the second run loads the first one's
    programs.) Nothing of the run outlives it: its tuner (and gradient program) is freed on
    return, without waiting for the garbage collector (matplotlib's figures leave reference
    cycles that held the calling frames)."""
    import gc

    from nsi_jax.cli import options
    from tuning import cli, run
    from tuning.objective import ObjectiveSpec
    from tuning.tuner import TuneSettings

    monkeypatch.setenv("NSI_JAX_CACHE_DIR", str(CACHE_ROOT))
    spec_file = _spec_file(tmp_path)
    assert cli.main([*TUNE, "--spec", spec_file, "--out", str(tmp_path / "cli")]) == 0
    robot = options.load_robot_cached("panda")
    job = run.TuneJob(
        robot=robot,
        spec=EpisodeSpec.from_yaml(spec_file),
        objective=ObjectiveSpec(),
        param=Parameterization.for_robot(robot, kind="diagonal"),
        settings=TuneSettings(steps=6, batch=B, heldout=4, eval_every=2, learning_rate=0.3),
        start=nsi_jax.Gains.default(robot),
    )
    gc.collect()
    gc.disable()
    try:
        before = {id(o) for o in gc.get_objects() if isinstance(o, Tuner)}  # this file's
        held = run.tune_into(tmp_path / "py", job, progress=False)
        left = [o for o in gc.get_objects() if isinstance(o, Tuner) and id(o) not in before]
    finally:
        gc.enable()
    assert not left
    written = sorted(p.name for p in (tmp_path / "py").iterdir())
    assert written == sorted([*run.OUTPUTS, CHECKPOINT])
    got = (tmp_path / "py" / "gains.yaml").read_bytes()
    assert got == (tmp_path / "cli" / "gains.yaml").read_bytes()
    assert held.loss_after <= held.loss_before
    with pytest.raises(nsi_jax.ConfigError, match="not empty"):  # never over a user's files
        run.tune_into(tmp_path / "py", job, progress=False)


@pytest.mark.parametrize(
    "extra, field",
    [
        (["--steps", "-1"], "--steps"),
        (["--batch", "0"], "--batch"),
        (["--freeze", "task_stiffness,task_damping,null_stiffness,null_damping"], "--freeze"),
        (["--freeze", "elbow"], "--freeze"),
        (["--risk", "cvar:2"], "--risk"),
        (["--param", "cholesky"], "--param"),
        (["--resume"], "--resume"),
        (["--spec", "/nonexistent/spec.yaml"], "--spec"),
        (["--robot", "no_such_robot"], "--robot"),
    ],
)
def test_tune_bad_input_one_line_and_nothing_written(tmp_path, capsys, extra, field):
    from tuning.cli import main

    out = tmp_path / "out"
    code = main(["tune", "--out", str(out), "--no-progress", *extra])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and field in err, err
    assert not out.exists()


def test_tune_refuses_a_non_empty_out(tmp_path, capsys):
    from tuning.cli import main

    (tmp_path / "keep.txt").write_text("mine")
    code = main(["tune", "--out", str(tmp_path), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "not empty" in err
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]


def test_tune_spec_file_with_bad_key(tmp_path, capsys):
    from tuning.cli import main

    spec = tmp_path / "spec.yaml"
    spec.write_text("timing: {duration_s: 0.1}\nbogus: 1\n")
    code = main(["tune", "--out", str(tmp_path / "o"), "--spec", str(spec), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "--spec" in err and "bogus" in err
    assert not (tmp_path / "o").exists()


def test_episode_spec_roundtrip_for_the_spec_file():
    assert EpisodeSpec.from_dict(SPEC.to_dict()) == SPEC

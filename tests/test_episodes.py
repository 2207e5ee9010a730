"""EpisodeSpec parsing/validation, deterministic sampling, pushes and payload randomization."""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import nsi_jax
from nsi_jax import ConfigError
from nsi_jax.simulation.episodes import EpisodeSpec, default_push_bodies, sample
from nsi_jax.simulation.scenario import plant_model, push_xfrc

SPEC = EpisodeSpec.from_dict(
    {
        "timing": {"duration_s": 0.5},
        "pushes": {"count": 3, "force_N": [10, 30], "onset_s": [0.0, 0.3]},
        "randomization": {
            "payload_mass_kg": [0.2, 1.0],
            "payload_com_m": 0.05,
            "joint_damping_scale": [0.5, 2.0],
            "initial_offset_rad": 0.1,
        },
        "sensing": {"delay_steps": [0, 3]},
    }
)


def test_yaml_roundtrip(tmp_path):
    import yaml

    p = tmp_path / "spec.yaml"
    p.write_text(yaml.safe_dump(SPEC.to_dict()))
    assert EpisodeSpec.from_yaml(p) == SPEC


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"timing": {"duration_s": 0}}, "timing.duration_s"),
        ({"timing": {"durration_s": 1}}, "durration_s"),
        ({"pushes": {"force_N": [30, 10]}}, "pushes.force_N"),
        ({"pushes": {"shape": "square"}}, "pushes.shape"),
        ({"target": {"kind": "spiral"}}, "target.kind"),
        ({"sensing": {"delay_steps": [2, 1]}}, "sensing.delay_steps"),
        ({"sensing": {"q_noise_rad": "a lot"}}, "sensing.q_noise_rad"),
        ({"randomization": {"payload_mass_kg": [-1, 0]}}, "randomization.payload_mass_kg"),
        ({"wrench": {"force_N": [1, 2]}}, "wrench.force_N"),
        ({"bogus": 1}, "bogus"),
    ],
)
def test_bad_spec_names_the_field(data, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        EpisodeSpec.from_dict(data)


def test_bad_yaml_file(tmp_path):
    p = tmp_path / "spec.yaml"
    p.write_text("timing: [unclosed")
    with pytest.raises(ConfigError, match="not valid YAML"):
        EpisodeSpec.from_yaml(p)
    with pytest.raises(ConfigError, match="file not found"):
        EpisodeSpec.from_yaml(tmp_path / "missing.yaml")


def test_unknown_push_body(panda):
    spec = SPEC.replace(pushes=replace(SPEC.pushes, bodies=("link4", "nope")))
    with pytest.raises(ConfigError, match="pushes.bodies: unknown body 'nope'"):
        sample(jax.random.key(0), spec, panda, 2)


def test_default_push_bodies_are_elbow_outward(panda):
    names = default_push_bodies(panda)
    assert names[-1] == "link7" and "link4" in names and "link1" not in names


def test_sampling_is_independent_of_batch_split(panda):
    key = jax.random.key(42)
    whole = sample(key, SPEC, panda, 6)
    parts = [sample(key, SPEC, panda, 2, start=s) for s in (0, 2, 4)]
    for name in whole._fields:
        a = getattr(whole, name)
        b = jnp.concatenate([getattr(p, name) for p in parts])
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(a, b, err_msg=name)
    again = sample(key, SPEC, panda, 6)
    np.testing.assert_array_equal(whole.push_force_world, again.push_force_world)
    other = sample(jax.random.key(43), SPEC, panda, 6)
    assert not np.allclose(whole.push_force_world, other.push_force_world)


def test_sampled_ranges(panda):
    eps = sample(jax.random.key(1), SPEC, panda, 64)
    mag = np.linalg.norm(eps.push_force_world, axis=-1)
    assert mag.min() >= 10 - 1e-4 and mag.max() <= 30 + 1e-4
    assert eps.push_onset.min() >= 0 and eps.push_onset.max() <= 300
    assert set(np.unique(eps.delay)) <= {0, 1, 2, 3} and len(np.unique(eps.delay)) > 1
    assert np.abs(eps.q_init - panda.q0).max() <= 0.1 + 1e-6
    assert np.linalg.norm(eps.payload_com, axis=-1).max() <= 0.05 + 1e-6
    ids = {
        mujoco.mj_name2id(panda.mj_model, mujoco.mjtObj.mjOBJ_BODY, b)
        for b in default_push_bodies(panda)
    }
    assert set(np.unique(eps.push_body)) <= ids


def test_pushes_land_on_the_sampled_bodies_at_the_sampled_times(panda):
    """xfrc_applied built by the engine is non-zero only on the pushed body, only inside
    [onset, onset + duration), with the sampled peak magnitude (half-sine peak ≤ 1)."""
    eps = sample(jax.random.key(2), SPEC.replace(pushes=replace(SPEC.pushes, count=1)), panda, 4)
    nbody = panda.mj_model.nbody
    f = jax.jit(lambda ep, k: push_xfrc(SPEC, nbody, ep, k))
    for i in range(4):
        ep = jax.tree.map(lambda x, i=i: x[i], eps)
        onset, length, body = int(ep.push_onset[0]), int(ep.push_steps[0]), int(ep.push_body[0])
        peak = 0.0
        for k in range(0, 500, 1):
            x = np.asarray(f(ep, k))
            inside = onset <= k < onset + length
            others = np.delete(x, body, axis=0)
            assert np.all(others == 0)
            assert np.all(x[body, 3:] == 0)
            if not inside:
                assert np.all(x[body] == 0), (k, onset, length)
            else:
                assert np.linalg.norm(x[body, :3]) > 0
                peak = max(peak, np.linalg.norm(x[body, :3]))
        np.testing.assert_allclose(peak, np.linalg.norm(ep.push_force_world[0]), rtol=0.02)


def test_switched_off_randomization_keeps_the_nominal_plant(panda):
    """Payload range [0, 0] and damping scale [1, 1]: the plant's masses, inertias and joint
    damping are the nominal model's own arrays, not per-episode copies under vmap (a batched
    output would make ``out_axes=None`` fail); only the timestep is set from the spec."""
    spec = EpisodeSpec.from_dict({"timing": {"duration_s": 0.1, "substeps": 2}})
    eps = sample(jax.random.key(3), spec, panda, 3)
    nominal = panda.mjx_model
    fields = lambda m: (m.body_mass, m.body_ipos, m.body_inertia, m.dof_damping)  # noqa: E731
    shared = jax.vmap(lambda ep: fields(plant_model(panda, spec, ep)), out_axes=None)(eps)
    for got, want in zip(shared, fields(nominal), strict=True):
        np.testing.assert_array_equal(got, want)
    m = plant_model(panda, spec, jax.tree.map(lambda x: x[0], eps))
    assert float(m.opt.timestep) == pytest.approx(0.0005)
    # switched on (SPEC), the same fields are per-episode
    with pytest.raises(ValueError):
        jax.vmap(lambda ep: fields(plant_model(panda, SPEC, ep)), out_axes=None)(
            sample(jax.random.key(3), SPEC, panda, 3)
        )


def test_payload_changes_the_model_as_sampled(panda):
    """The plant's flange body gets the sampled mass and COM; its gravity torque equals MuJoCo
    C's with the same point mass added (inertia is approximate, so only g is compared)."""
    eps = sample(jax.random.key(3), SPEC, panda, 2)
    ep = jax.tree.map(lambda x: x[0], eps)
    m = plant_model(panda, SPEC, ep)
    b = panda.ee_body_id
    mj = panda.mj_model
    m0, c0 = mj.body_mass[b], mj.body_ipos[b]
    mp, cp = float(ep.payload_mass), np.asarray(ep.payload_com, np.float64)
    assert float(m.body_mass[b]) == pytest.approx(m0 + mp, rel=1e-6)
    np.testing.assert_allclose(m.body_ipos[b], (m0 * c0 + mp * cp) / (m0 + mp), atol=1e-6)
    np.testing.assert_allclose(m.dof_damping, mj.dof_damping * ep.damping_scale, rtol=1e-6)
    mj2 = mujoco.MjModel.from_xml_path(str(panda.path))
    mj2.body_mass[b] = m0 + mp
    mj2.body_ipos[b] = (m0 * c0 + mp * cp) / (m0 + mp)
    d2 = mujoco.MjData(mj2)
    d2.qpos[:] = panda.q0
    mujoco.mj_forward(mj2, d2)
    d = nsi_jax.make_state(panda, panda.q0, np.zeros(7), model=m)
    np.testing.assert_allclose(d.qfrc_bias, d2.qfrc_bias, rtol=1e-4, atol=1e-4)
    # and the nominal model still gives the payload-free gravity the controller believes in
    g_nom = nsi_jax.plant.dynamics.gravity_torque(
        panda, panda.mjx_model, d, body_ipos=panda.mjx_model.body_ipos
    )
    d3 = mujoco.MjData(mj)
    d3.qpos[:] = panda.q0
    mujoco.mj_forward(mj, d3)
    np.testing.assert_allclose(g_nom, d3.qfrc_bias, rtol=1e-4, atol=1e-4)


def test_release_programs_forgets_what_the_builders_built(panda):
    """The program builders cache per static configuration (the same object comes back) until
    release_programs, after which the next call builds a new one (nothing is compiled here)."""
    from nsi_jax.runtime.jit import release_programs
    from nsi_jax.simulation import engine, episodes

    spec = EpisodeSpec()
    config = nsi_jax.ControllerConfig()
    sampler = episodes.sampler(spec, panda)
    batch = engine.compiled_batch(panda, spec, config, 1)
    assert episodes.sampler(spec, panda) is sampler
    assert engine.compiled_batch(panda, spec, config, 1) is batch
    release_programs()
    assert episodes.sampler(spec, panda) is not sampler
    assert engine.compiled_batch(panda, spec, config, 1) is not batch

"""``nsi-jax check``: re-simulation against the recorded tuning figures, and the margins.

Small sizes: the tuning tests' short scenario (0.1 s, early push), 4 held-out episodes. The
recorded figures come from the tuner's own evaluation path (``Tuner.evaluate``), the
provenance is built the way ``nsi-jax tune`` builds it, so the test checks that ``check``
reproduces what ``tune`` would have recorded.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import CACHE_ROOT, short_tuning_settings, short_tuning_spec

import nsi_jax
from nsi_jax.files.gains_io import save_gains
from nsi_jax.runtime import cache
from tuning import check as chk
from tuning import objective as ob
from tuning import report
from tuning.cli import main
from tuning.params import Parameterization
from tuning.tuner import Tuner

SPEC = short_tuning_spec()  # the tuning tests' scenario and settings: their programs
SETTINGS = short_tuning_settings()


@pytest.fixture(scope="module", autouse=True)
def _caches(program_caches):
    yield


@pytest.fixture(scope="module")
def recorded_file(panda, tmp_path_factory) -> Path:
    """A canonical gains file with the provenance ``nsi-jax tune`` writes (default gains)."""
    param = Parameterization.for_robot(panda)
    problem = ob.make_problem(panda, param, SPEC)
    tuner = Tuner(problem, SETTINGS)
    theta = jax.tree.map(jnp.asarray, param.init_theta(nsi_jax.Gains.default(panda)))
    loss, res = tuner.evaluate(theta)
    prov = {
        "tool": "nsi-jax tune",
        "seed": SETTINGS.seed,
        "heldout_seed": SETTINGS.heldout_seed,
        "settings": SETTINGS.to_dict(),
        "risk": "mean",
        "spec": SPEC.to_dict(),
        "objective": problem.objective.to_dict(),
        "heldout": {"after": report.summary(loss, res.metrics)},
    }
    prov = json.loads(json.dumps(prov, default=float))
    path = tmp_path_factory.mktemp("check") / "gains.yaml"
    save_gains(path, tuner.gains(theta), panda, meta=prov)
    return path


def test_bisection_finds_the_last_passing_value():
    for limit in (0, 3, 7, 20):
        assert chk._bisect_int(lambda k, lim=limit: k <= lim, 20) == limit
    assert chk._bisect_int(lambda k: True, 20) == 20
    for edge in (0.0, 0.37, 2.5):
        x = chk._bisect_float(lambda v, e=edge: v <= e, 5.0, 0.01)
        assert edge - 0.01 <= x <= edge  # within one resolution step, never past the edge
    assert chk._bisect_float(lambda v: False, 5.0, 0.01) == 0.0
    assert chk._bisect_float(lambda v: True, 5.0, 0.01) == 5.0


def test_check_reproduces_the_recorded_figures(panda, recorded_file):
    """Same episodes, same law, same program: the figures equal the recorded ones (1e-6
    relative: JSON round trip of float64 numbers), and every row is within noise."""
    src = chk.load_source(recorded_file, panda)
    assert src.family is None and src.fmt == "canonical"
    ho = chk.heldout_setup(src.provenance)
    assert (ho.episodes, ho.seed) == (SETTINGS.heldout, SETTINGS.heldout_seed)
    assert ho.spec == SPEC
    now, res, losses = chk.evaluate(panda, src, ho)
    rows = chk.compare(src.provenance["heldout"]["after"], now, res.metrics, losses)
    assert {r["key"] for r in rows} >= {"loss", "rms_pos_mm", "peak_pos_mm", "diverged"}
    for r in rows:
        assert r["ok"], r
        assert np.isclose(r["now"], r["recorded"], rtol=1e-6, atol=1e-12), r


def test_check_flags_other_gains(panda, recorded_file):
    """Three times the task stiffness: on the recorded episodes (a paired comparison, 1 %
    tolerance) the position figures are flagged; with a sampling-noise tolerance (another
    held-out set) 4 episodes are too few to tell, and the tolerance says so (wider)."""
    src = chk.load_source(recorded_file, panda)
    g = src.gains
    stiffer = dataclasses.replace(src, gains=dataclasses.replace(g, K_task=3.0 * g.K_task))
    ho = chk.heldout_setup(src.provenance)
    now, res, losses = chk.evaluate(panda, stiffer, ho)
    rows = {
        r["key"]: r
        for r in chk.compare(src.provenance["heldout"]["after"], now, res.metrics, losses)
    }
    assert not rows["loss"]["ok"]
    assert not rows["rms_pos_mm"]["ok"], rows["rms_pos_mm"]
    assert rows["rms_pos_mm"]["now"] < rows["rms_pos_mm"]["recorded"]
    noisy = chk.compare(src.provenance["heldout"]["after"], now, res.metrics, losses, False)
    noisy = {r["key"]: r for r in noisy}
    assert noisy["rms_pos_mm"]["tolerance"] > 10 * rows["rms_pos_mm"]["tolerance"]
    assert "DIFFERS" in chk.compare_table(list(rows.values()))


def test_margins_are_the_last_passing_values(panda, recorded_file):
    """The returned margins pass and one step (delay) or one resolution (payload) more fails;
    the peak limit is set just above the nominal peak so that both margins are finite."""
    src = chk.load_source(recorded_file, panda)
    ho = chk.heldout_setup(src.provenance)
    peak = src.provenance["heldout"]["after"]["peak_pos_mm"] * 1e-3
    settings = chk.MarginSettings(
        peak_limit_m=1.3 * peak,
        max_extra_delay_steps=12,
        max_payload_kg=4.0,
        payload_resolution_kg=0.1,
    )
    m = chk.margins(panda, src, ho, settings)
    assert m["nominal_passes"]
    assert 0 <= m["extra_delay_steps"] <= 12 and 0.0 <= m["payload_kg"] <= 4.0
    # re-evaluate around the margins with the same compiled program
    spec = chk.stress_spec(ho.spec, settings)
    from nsi_jax.simulation import engine

    program = engine.batch_program(panda, spec, src.config, 10, cache.program_dir())
    base = engine.sample_program(panda, ho.spec, cache.program_dir())(
        jax.random.key(ho.seed), jnp.arange(ho.episodes)
    )

    def passes(delay=0, payload=None):
        eps = base._replace(delay=base.delay + delay)
        if payload is not None:
            eps = eps._replace(payload_mass=jnp.full_like(base.payload_mass, payload))
        return chk._passes(program(src.gains, eps).metrics, settings.peak_limit_m)

    assert passes(delay=m["extra_delay_steps"])
    if not m["extra_delay_at_search_limit"]:
        assert not passes(delay=m["extra_delay_steps"] + 1)
    assert passes(payload=m["payload_kg"])
    if not m["payload_at_search_limit"]:
        assert not passes(payload=m["payload_kg"] + settings.payload_resolution_kg)
    text = chk.margins_text(m)
    assert "extra delay" in text and "payload" in text


def test_check_command(panda, recorded_file, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("NSI_JAX_CACHE_DIR", str(CACHE_ROOT))  # the programs compiled above
    out = tmp_path / "check.json"
    code = main(["check", str(recorded_file), "--no-margins", "--json", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "DIFFERS" not in captured.out and "loss" in captured.out
    doc = json.loads(out.read_text())
    assert doc["law"] == "nsi_jax" and all(r["ok"] for r in doc["comparison"])


@pytest.mark.parametrize(
    "extra, field",
    [
        (["--format", "ros"], "--format"),
        (["--episodes", "0"], "--episodes"),
        (["--peak-limit-mm", "-1"], "--peak-limit-mm"),
    ],
)
def test_check_bad_input_is_one_line(recorded_file, capsys, extra, field):
    code = main(["check", str(recorded_file), *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("nsi-jax: error:") and field in err
    assert len(err.splitlines()) == 1


def test_check_missing_file(tmp_path, capsys):
    code = main(["check", str(tmp_path / "nope.yaml")])
    err = capsys.readouterr().err
    assert code == 2 and "not found" in err


def test_check_record_stores_the_margins(panda, recorded_file, tmp_path, capsys, monkeypatch):
    """--record adds meta.margins to a copy of the canonical file; gains and the rest of meta
    stay as they were. Same search settings as the margins test (same compiled program)."""
    import yaml

    from nsi_jax.files.gains_io import load_gains

    monkeypatch.setenv("NSI_JAX_CACHE_DIR", str(CACHE_ROOT))
    path = tmp_path / "gains.yaml"
    path.write_bytes(recorded_file.read_bytes())
    before = yaml.safe_load(path.read_text())
    peak_mm = before["meta"]["heldout"]["after"]["peak_pos_mm"]
    args = ["check", str(path), "--record", "--max-extra-delay", "12", "--max-payload-kg", "4"]
    code = main([*args, "--peak-limit-mm", str(1.3 * peak_mm)])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert "robustness margins" in out.out
    after = yaml.safe_load(path.read_text())
    margins = after["meta"].pop("margins")
    assert margins["nominal_passes"] and margins["extra_delay_steps"] >= 0
    assert after["meta"] == before["meta"]
    g0, g1 = load_gains(recorded_file, panda), load_gains(path, panda)
    for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(g1), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # --record needs a canonical file and the margins
    assert main(["check", str(path), "--record", "--no-margins"]) == 2
    # the export's header carries them
    exported = tmp_path / "franka.yaml"
    assert main(["export", str(path), "--format", "franka_ros2", "-o", str(exported)]) == 0
    header = exported.read_text()
    assert "# robustness margins (nsi-jax check" in header
    assert f"extra delay: {margins['extra_delay_steps']} steps" in header


def test_check_of_an_exported_franka_file_reproduces_the_family_figures(
    panda, tmp_path, capsys, monkeypatch
):
    """The chain `tune --family franka_ros2` → `export --format franka_ros2` → `check`: the
    canonical file carries the franka-law held-out figures the way `tune --family` records
    them (Tuner.evaluate of a franka_ros2 problem; the gradient part of a tune is tested in
    test_tuning), the export holds the gains exactly, and check — running franka_ros2's law
    from the exported file alone — reproduces the recorded figures on the same episodes."""
    from nsi_jax.files import families

    monkeypatch.setenv("NSI_JAX_CACHE_DIR", str(CACHE_ROOT))  # check reuses the programs
    family = "franka_ros2"
    options = families.resolve_options(family, {})
    param = Parameterization.for_robot(panda, family=family)
    problem = ob.make_problem(panda, param, SPEC, config=families.family_config(family, options))
    tuner = Tuner(problem, SETTINGS)
    gains0 = families.family_default_gains(family, panda)[0]
    theta = jax.tree.map(jnp.asarray, param.init_theta(gains0))
    loss, res = tuner.evaluate(theta)
    prov = {
        "tool": "nsi-jax tune",
        "heldout_seed": SETTINGS.heldout_seed,
        "settings": SETTINGS.to_dict(),
        "spec": SPEC.to_dict(),
        "objective": problem.objective.to_dict(),
        "family": family,
        "family_options": options,
        "heldout": {"after": report.summary(loss, res.metrics)},
    }
    canonical = tmp_path / "gains.yaml"
    save_gains(canonical, tuner.gains(theta), panda, meta=json.loads(json.dumps(prov)))
    exported = tmp_path / "franka.yaml"
    assert main(["export", str(canonical), "--format", family, "-o", str(exported)]) == 0
    assert "changes: none" in exported.read_text()
    capsys.readouterr()
    doc_path = tmp_path / "check.json"
    args = ["check", str(exported), "--format", family, "--no-margins", "--json", str(doc_path)]
    assert main(args) == 0
    out = capsys.readouterr()
    assert "law: franka_ros2" in out.out and "DIFFERS" not in out.out, out.out
    doc = json.loads(doc_path.read_text())
    assert doc["law"] == family and all(r["ok"] for r in doc["comparison"])
    # the same gains under nsi_jax's own law give other figures: check would notice
    src = chk.load_source(canonical, panda)
    own = dataclasses.replace(src, config=chk.ControllerConfig(), family=None)
    now, res2, losses = chk.evaluate(panda, own, chk.heldout_setup(src.provenance))
    rows = chk.compare(prov["heldout"]["after"], now, res2.metrics, losses)
    assert not all(r["ok"] for r in rows)


def test_a_lossy_export_prints_what_the_conversion_costs(
    panda, recorded_file, tmp_path, capsys, monkeypatch
):
    """Canonical gains of nsi_jax's law exported to franka_ros2: the export re-simulates the
    converted gains under franka_ros2's law on the tune's held-out set and prints that loss
    next to the tuned one; it is the loss `check` computes from the exported file (printed to
    4 significant digits). --no-simulate skips it; an export that holds the gains exactly (the
    same family) does not simulate."""
    monkeypatch.setenv("NSI_JAX_CACHE_DIR", str(CACHE_ROOT))
    from nsi_jax.files.gains_io import read_yaml

    src = recorded_file
    out = tmp_path / "franka.yaml"
    assert main(["export", str(src), "--format", "franka_ros2", "-o", str(out)]) == 0
    err = capsys.readouterr().err
    line = next(ln for ln in err.splitlines() if "re-simulated with franka_ros2's law" in ln)
    recorded = read_yaml(src)["meta"]["heldout"]["after"]["loss"]
    assert f"vs tuned {recorded:.4g}" in line
    s = chk.load_source(out, panda, "franka_ros2")
    now, _, _ = chk.evaluate(panda, s, chk.heldout_setup(s.provenance))
    assert f"loss {now['loss']:.4g} vs" in line
    assert "re-simulated with franka_ros2's law" in out.read_text()  # and in the header
    out2 = tmp_path / "franka2.yaml"
    argv = ["export", str(src), "--format", "franka_ros2", "-o", str(out2), "--no-simulate"]
    assert main(argv) == 0
    assert "re-simulated" not in capsys.readouterr().err

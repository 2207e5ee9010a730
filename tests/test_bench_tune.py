"""``nsi-jax bench tune``: options, the table and ratio arithmetic on fake traces, the CMA-ES
skip. No simulation runs here (the benchmark itself is the big run)."""

from __future__ import annotations

import math
import sys

import pytest

from nsi_jax.errors import ConfigError
from tuning.benchmarks import tune as bt


def test_defaults_and_quick():
    a = bt.parse_args([])
    assert a.kinds == ("diagonal", "full")
    assert a.method_list == ("gradient", "cma", "random", "fd")
    from tuning.tuner import TuneSettings

    assert a.budget_s == 240.0  # same minibatch and held-out sizes as `nsi-jax tune`
    assert (a.batch, a.heldout) == (TuneSettings().batch, TuneSettings().heldout)
    assert a.eval_every_s == pytest.approx(20.0)  # budget / 12
    q = bt.parse_args(["--quick", "--batch", "8"])
    assert q.budget_s == bt.QUICK["budget_s"] and q.heldout == bt.QUICK["heldout"]
    assert q.batch == 8  # an explicit option wins over --quick
    assert q.kinds == ("diagonal",)
    m = bt.parse_args(["--methods", "cma,gradient,cma", "--param", "full"])
    assert m.method_list == ("cma", "gradient") and m.kinds == ("full",)


@pytest.mark.parametrize(
    ("argv", "field"),
    [
        (["--param", "diag"], "--param"),
        (["--param", ","], "--param"),
        (["--methods", "gradient,bfgs"], "--methods"),
        (["--budget-s", "0"], "--budget-s"),
        (["--budget-s", "nan"], "--budget-s"),
        (["--batch", "0"], "--batch"),
        (["--heldout", "-1"], "--heldout"),
        (["--duration", "-0.5"], "--duration"),
        (["--eval-every-s", "0"], "--eval-every-s"),
        (["--fd-step", "0"], "--fd-step"),
    ],
)
def test_bad_options_name_the_field(argv, field):
    with pytest.raises(ConfigError, match=f"^{field}:"):
        bt.parse_args(argv)


def test_bad_option_through_the_command_exits_2(capsys):
    from tuning import cli

    assert cli.main(["bench", "tune", "--methods", "bfgs"]) == 2
    err = capsys.readouterr().err
    assert "--methods" in err and "bfgs" in err


def test_time_to_reach_interpolates():
    t, loss = [0.0, 10.0, 20.0, 30.0], [10.0, 8.0, 4.0, 3.0]
    # 6 lies halfway between 8 (10 s) and 4 (20 s)
    assert bt.time_to_reach(t, loss, 6.0) == pytest.approx(15.0, abs=1e-12)
    assert bt.time_to_reach(t, loss, 6.0, interpolate=False) == 20.0
    assert bt.time_to_reach(t, loss, 4.0) == pytest.approx(20.0)
    assert bt.time_to_reach(t, loss, 12.0) == 0.0  # already there at the start
    assert bt.time_to_reach(t, loss, 2.0) is None  # never
    # the first crossing counts, not a later one; a NaN checkpoint is never "reached"
    assert bt.time_to_reach([0, 1, 2, 3], [5.0, 1.0, 9.0, 1.0], 2.0) == pytest.approx(0.75)
    assert bt.time_to_reach([0, 1, 2], [5.0, math.nan, 1.0], 2.0) == 2.0
    with pytest.raises(ValueError, match="differ in length"):
        bt.time_to_reach([0.0, 1.0], [1.0], 0.5)


def _trace(method, kind, walls, losses, episodes=None, compile_s=1.0):
    t = bt.Trace(method, kind, iterations=len(walls) - 1, compile_s=compile_s)
    for i, (w, loss) in enumerate(zip(walls, losses, strict=True)):
        t.add(w, (episodes or 32) * i, loss, None)
    return t


def _fake():
    return [
        _trace("gradient", "full", [0, 10, 20, 40], [10.0, 8.0, 4.0, 2.0]),
        _trace("cma", "full", [0, 50, 100], [10.0, 7.0, 6.0]),
        _trace("random", "full", [0, 50, 100], [10.0, 9.0, 8.5]),
        _trace("gradient", "diagonal", [0, 30, 60, 90], [10.0, 9.0, 7.0, 5.0]),
        _trace("cma", "diagonal", [0, 50, 100], [10.0, 8.0, 7.0]),
    ]


def test_summary_ratios_and_targets():
    rows = bt.summarize(_fake())
    by = {(r["method"], r["param"]): r for r in rows}
    g = by["gradient", "full"]
    assert g["cma_final_loss"] == 6.0
    assert g["t_reach_s"] == pytest.approx(15.0)  # 8 → 4 between 10 s and 20 s
    assert g["t_reach_checkpoint_s"] == 20.0
    assert g["ratio_vs_cma_wall"] == pytest.approx(0.15)
    assert g["final_loss"] == 2.0 and g["episodes"] == 96 and g["wall_s"] == 40
    assert by["cma", "full"]["ratio_vs_cma_wall"] == pytest.approx(1.0)
    assert by["random", "full"]["t_reach_s"] is None
    gd = by["gradient", "diagonal"]
    assert gd["t_reach_s"] == pytest.approx(60.0)  # exactly CMA's final 7 at 60 s
    assert gd["ratio_vs_cma_wall"] == pytest.approx(0.6)

    checks = {v["param"]: v for v in bt.verdicts(rows)}
    assert checks["full"]["met"] and checks["full"]["target_ratio"] == 0.2
    assert not checks["diagonal"]["met"]
    assert "MISSED by 1.20×" in checks["diagonal"]["text"]  # 0.6 / 0.5

    table = bt.format_table(rows)
    lines = table.splitlines()
    assert len(lines) == 2 + len(rows)
    assert "0.150" in lines[2] and "15.0" in lines[2]
    assert "never" in lines[4]  # random search never reached CMA-ES's final loss


def test_never_reached_is_reported_as_missed():
    traces = [
        _trace("gradient", "full", [0, 10], [10.0, 9.0]),
        _trace("cma", "full", [0, 100], [10.0, 6.0]),
    ]
    (v,) = bt.verdicts(bt.summarize(traces))
    assert not v["met"] and v["ratio"] is None
    assert "never reached" in v["text"] and "1.50×" in v["text"]  # 9 / 6


def test_without_cma_no_ratios(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "cma", None)  # import cma raises ImportError
    assert bt.load_cma() is None
    assert "CMA-ES skipped" in capsys.readouterr().err
    traces = [t for t in _fake() if t.method != "cma"]
    rows = bt.summarize(traces)
    assert all(r["ratio_vs_cma_wall"] is None and r["cma_final_loss"] is None for r in rows)
    assert bt.verdicts(rows) == []
    assert "n/a" in bt.format_table(rows).splitlines()[2]


def test_clock_excludes_stopped_time(monkeypatch):
    now = iter([0.0, 2.0, 10.0, 11.5])
    monkeypatch.setattr(bt.time, "perf_counter", lambda: next(now))
    c = bt.Clock()
    c.start()  # 0
    c.stop()  # 2
    c.start()  # 10
    c.stop()  # 11.5
    assert c.elapsed == pytest.approx(3.5)


def test_popsize_is_cmas_default():
    assert bt.popsize(26) == 13 and bt.popsize(62) == 16


def test_cold_start_ratio():
    rows = bt.summarize(_fake())  # full: gradient reaches CMA's final at 15 s, CMA ran 100 s
    pw = {"forward_s": 21.0, "forward_source": "exported"}
    pw |= {"gradient_s": 121.0, "gradient_source": "exported"}
    # compile_s is 1 s on both sides: (15 + 120) / (100 + 20)
    assert bt.cold_start_ratio(rows, pw, "full") == pytest.approx(135.0 / 120.0)
    assert bt.cold_start_ratio(rows, {**pw, "gradient_source": "loaded"}, "full") is None
    assert bt.cold_start_ratio(rows, None, "full") is None

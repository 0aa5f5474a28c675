"""The Bolt Lifesaver model against the seed paper: equations, periods, filter, and its claims."""

from __future__ import annotations

import json

import numpy as np
import pytest
import sympy as sp

import cbfkit
from cbfkit import cli
from cbfkit.models import bolt, waves

P = bolt.Params()
S = bolt.symbols


def test_parameters_are_tables_1_and_2():
    assert (P.m1, P.k1, P.d1, P.m2, P.k2, P.d2) == (221e3, 1225e3, 5e3, 3e3, 500e3, 0.5e3)
    assert (P.F_min, P.F_max, P.b, P.gamma1, P.gamma2) == (10e3, 100e3, 300e3, 10.0, 20.0)


def test_undamped_periods_2p7_and_0p48():
    t1, t2 = bolt.undamped_periods(P)
    assert t1 == pytest.approx(2.7, abs=0.02)
    assert t2 == pytest.approx(0.48, abs=0.005)


def test_design_model_has_the_physical_signs():
    sysm = bolt.system(P)
    assert sysm.g[3, 0] == -1 / S.m2  # eq. 18: m2 x4' = F_m - F_g - d2 x4
    assert sysm.e[2, 0] == 1 / S.m1
    x1, x2, x3, x4 = S.x
    assert sp.simplify(sysm.f[3] - (S.k2 * (x1 - x2) - S.d2 * x4) / S.m2) == 0
    assert sp.simplify(sysm.f[2] - (-S.d1 * x3 - S.k1 * x1 - S.k2 * (x1 - x2)) / S.m1) == 0


def test_plant_has_the_slack_line():
    pl = bolt.plant(P)
    xdot = cbfkit.codegen.compile_scalar(
        list(pl.xdot), [pl.states, pl.inputs, pl.disturbances, tuple(pl.params)]
    )
    p = list(pl.params.values())
    taut = xdot([0.1, 0.05, 0.0, 0.0], [0.0], [0.0], p)
    slack = xdot([0.05, 0.1, 0.0, 0.0], [0.0], [0.0], p)
    assert taut[3] == pytest.approx(P.k2 * 0.05 / P.m2)
    assert slack[3] == 0.0 and slack[2] == pytest.approx(-P.k1 * 0.05 / P.m1)


def test_quasi_static_estimate_cancels_the_floater_acceleration(rng):
    sysm = bolt.system(P)
    x3dot = sysm.xdot[2].subs(S.F_w, bolt.wave_estimate(P))
    assert sp.simplify(x3dot) == 0


def test_nominal_is_eq_21():
    law = cbfkit.codegen.compile_scalar([bolt.nominal(P)], [S.x, (S.F_min, S.F_max, S.b)])
    for x4, want in ((-1.0, 10e3), (0.1, 40e3), (1.0, 100e3)):
        assert law([0, 0, 0, x4], [P.F_min, P.F_max, P.b])[0] == pytest.approx(want)


def _paper_interval(x, p: bolt.Params) -> float:
    """Eqs. 26-33 written out by hand (h = -B, g = -e4/m2, w = quasi-static estimate)."""
    x1, x2, x3, x4 = x
    F_m = p.k2 * (x1 - x2)
    k0 = min(max(p.F_min + p.b * x4, p.F_min), p.F_max)
    w = p.d1 * x3 + p.k1 * x1 + F_m
    x3dot = (w - p.d1 * x3 - p.k1 * x1 - F_m) / p.m1  # = 0 by construction
    x4dot_f = (F_m - p.d2 * x4) / p.m2
    rows = []
    for sign, bound in ((1.0, p.F_min), (-1.0, p.F_max)):
        h = sign * (F_m - bound)
        hdot = sign * p.k2 * (x3 - x4)
        psi1 = hdot + p.gamma1 * h
        # psi1' = sign k2 (x3' - x4') + gamma1 hdot,  x4' = x4dot_f - u/m2
        c = sign * p.k2 * (x3dot - x4dot_f) + p.gamma1 * hdot + p.gamma2 * psi1
        a = sign * p.k2 / p.m2
        rows.append((a, c))
    lo = max(-c / a for a, c in rows if a > 0)
    hi = min(-c / a for a, c in rows if a < 0)
    return min(max(k0, lo), hi)


@pytest.mark.parametrize("solver", ["interval", "auto", "daqp", "clarabel", "osqp"])
def test_filter_matches_an_independent_derivation(rng, solver):
    if solver not in cbfkit.solvers():
        pytest.skip(f"{solver} not installed")
    flt = bolt.safety_filter(P, solver=solver)
    for _ in range(60):
        x1 = rng.normal(0, 0.4)
        x = np.array([x1, x1 - rng.uniform(0.0, 0.25), rng.normal(0, 0.5), rng.normal(0, 0.5)])
        want = _paper_interval(x, P)
        assert flt(x)[0] == pytest.approx(want, rel=1e-6, abs=1e-6 * 1e5)


def test_default_filter_is_exact_and_uses_the_estimate():
    flt = bolt.safety_filter(P)
    assert flt.solver == "interval"
    assert isinstance(flt.disturbance, cbfkit.Estimated)


@pytest.fixture(scope="module")
def paper_run():
    # the paper's controller: true state, quasi-static wave estimate (Hm0 of this record: 1.45 m)
    return bolt.run(duration=200.0, seed=3, estimator="quasi-static")


def test_paper_claims_in_numbers(paper_run):
    m = paper_run.metrics
    n, c = m["nominal"], m["cbf"]
    assert m["comparison"]["pto_band_rms_reduction"] >= 0.60  # the 0.48 s ring virtually removed
    assert m["comparison"]["power_loss_fraction"] <= 0.10  # little power given up
    assert c["F_m_min"] >= P.F_min - 5e3 and c["F_m_max"] <= P.F_max + 10e3
    assert n["slack_fraction"] > 0.02 and c["slack_fraction"] == 0.0  # nominal slackens the line
    assert n["F_m_max"] > P.F_max + 20e3
    assert c["status_counts"]["INFEASIBLE"] == 0


def test_filter_only_acts_near_the_limits(paper_run):
    traj = paper_run.trajectories["cbf"]
    nominal = traj.status == cbfkit.Status.NOMINAL
    assert np.array_equal(traj.u[nominal], traj.u_nominal[nominal])
    assert 0.05 < np.mean(~nominal) < 0.6


def test_sea_state_of_the_run(paper_run):
    sea = paper_run.metrics["run"]["sea"]
    assert sea["tp_s"] == 10.0 and sea["hm0_realised_m"] == pytest.approx(1.5, rel=0.15)


def test_cli_writes_its_files(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["run", "bolt", "--duration", "30", "--out", str(out)]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"metrics.json", "fig5_forces.png", "fig6_zoom.png", "psd_mooring_force.png"} <= names
    assert {"trajectory_nominal.nc", "trajectory_cbf.nc"} <= names
    data = json.loads((out / "metrics.json").read_text())
    assert set(data["metrics"]) >= {"nominal", "cbf", "comparison", "run"}
    assert data["metrics"]["cbf"]["solve_time"]["median_us"] > 0
    assert data["options"]["duration"] == 30.0
    printed = capsys.readouterr().out
    assert "F_m PTO-band RMS [kN]" in printed and "wrote 7 files" in printed
    assert "fig_estimation.png" in names  # the default estimator is the Kalman filter
    cbf = data["metrics"]["cbf"]
    assert cbf["estimator"] == "kalman" and cbf["k2_estimate"] == P.k2
    assert {"x1_hat_rms_error", "x3_hat_rms_error", "w_hat_rms_error"} <= set(cbf)
    assert "time outside F_m in [10, 100] kN [%]" in printed
    assert "largest violation of F_m [kN]" in printed


@pytest.mark.parametrize(
    "argv, code, msg",
    [
        (["run", "bolt", "--duration", "abc"], 2, "invalid float value: 'abc'"),
        (["run", "bolt", "--hs", "-1", "--duration", "5"], 1, "hs must be finite and > 0"),
        (["run", "bolt", "--solver", "nosuch", "--duration", "5"], 1, "nosuch"),
        (["run", "bolt", "--save-every", "0", "--duration", "5"], 2, "--save-every must be >= 1"),
        (["run", "nosuch"], 2, "unknown scenario 'nosuch'"),
        (["run", "bolt", "--estimator", "ekf", "--duration", "5"], 2, "invalid choice: 'ekf'"),
        (["run", "bolt", "--k2-error", "-1", "--duration", "5"], 1, "k2_error must be"),
        (
            ["run", "bolt", "--estimator", "true", "--adapt-k2", "true", "--duration", "5"],
            1,
            "adapt_k2 needs the sensors of estimator='kalman'",
        ),
        (  # the bare flag turns it on (and reaches the scenario's own check)
            ["run", "bolt", "--estimator", "true", "--adapt-k2", "--duration", "5"],
            1,
            "adapt_k2 needs the sensors of estimator='kalman'",
        ),
        (
            ["run", "bolt", "--adapt-k2", "maybe", "--duration", "5"],
            2,
            "argument --adapt-k2: expected no value (on) or one of 1/true/yes/on/0/false/no/off;"
            " got 'maybe'",
        ),
        (["run", "bolt", "--noise", "-0.5", "--duration", "5"], 1, "noise must be a finite"),
        (["run", "bolt", "--kappa", "nan", "--duration", "5"], 1, "kappa must be a finite"),
    ],
)
def test_bad_options_get_a_clear_message(argv, code, msg, tmp_path, capsys):
    argv = [*argv, "--out", str(tmp_path / "x")] if argv[1] == "bolt" else argv
    try:
        got = cli.main(argv)
    except SystemExit as exc:  # argparse's own errors
        got = exc.code
    assert got == code
    assert msg in capsys.readouterr().err


@pytest.mark.parametrize(
    "flags, want",
    [
        ([], False),
        (["--adapt-k2"], True),
        (["--adapt-k2", "--duration", "5"], True),
        (["--adapt-k2", "true"], True),
        (["--adapt-k2", "false"], False),
        (["--adapt-k2=off"], False),
        (["--adapt-k2", "1"], True),
    ],
)
def test_adapt_k2_is_a_bare_flag_and_still_takes_a_value(flags, want):
    parser = cli._scenario_parser(bolt.scenario, "cbfkit run bolt")
    assert parser.parse_args(flags).adapt_k2 is want


def test_help_lists_every_option(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["run", "bolt", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    flags = ("--duration", "--dt", "--seed", "--hs", "--tp", "--solver", "--out", "--estimator")
    for flag in (*flags, "--k2-error", "--adapt-k2", "--noise", "--kappa"):
        assert flag in text


def test_waves_default_sea_is_reproducible():
    a = waves.irregular_sea(waves.SeaState(1.5, 10.0), 10.0, 0.01, seed=3)
    b = waves.irregular_sea(waves.SeaState(1.5, 10.0), 10.0, 0.01, seed=3)
    assert np.array_equal(a.force, b.force)


@pytest.fixture(scope="module")
def kalman_run():
    return bolt.run(duration=100.0, seed=7, hs=2.0, tp=9.0, solver="interval")


def test_the_kalman_loop_keeps_the_bounds(kalman_run):
    # sensors only (default noise), Kalman state and wave-force estimate, robust margins
    c = kalman_run.metrics["cbf"]
    assert c["estimator"] == "kalman"
    assert c["F_m_violation_time_fraction"] <= 0.01 and c["F_m_violation_max_violation"] <= 1e3
    assert kalman_run.metrics["comparison"]["pto_band_rms_reduction"] >= 0.60
    assert c["x1_hat_rms_error"] < 1e-3 and c["w_hat_rms_error"] < 5e3
    traj = kalman_run.trajectories["cbf"]
    assert traj.observed and np.all(traj.margin > 0)


def test_units_cover_every_metric_and_the_bounds_are_declared(kalman_run):
    from cbfkit.scenario import missing_units

    assert missing_units(kalman_run.metrics, kalman_run.units) == []
    assert kalman_run.bounds == {"F_m": (P.F_min, P.F_max, "N")}
    c = kalman_run.metrics["cbf"]["outside_bounds"]["F_m"]
    assert c["time_fraction"] == kalman_run.metrics["cbf"]["F_m_violation_time_fraction"]
    assert bolt.scenario.min_duration >= waves.DEFAULT_RAMP
    assert "ramp" in bolt.scenario.min_duration_reason
    assert {"F_m", "power", "F_w"} <= set(kalman_run.signals)


def test_figures_are_drawn(kalman_run, tmp_path):
    pytest.importorskip("matplotlib")
    paths = kalman_run.figures(tmp_path)
    assert {p.name for p in paths} >= {
        "fig5_forces.png",
        "psd_mooring_force.png",
        "fig_estimation.png",
    }
    assert all(p.stat().st_size > 10_000 for p in paths)

"""cbfkit sweep: cells equal single runs, crash and resume, re-runs, Dask clusters, errors.

Every sweep here is a few Bolt cells of 2 s (the metrics are short-run numbers, but the same
computation as 600 s runs), on a module-wide distributed.LocalCluster unless a test is about
the cluster itself.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import cbfkit

pytest.importorskip("distributed")
pytest.importorskip("zarr")
pytest.importorskip("xarray")

from cbfkit.cli import main as cli_main
from cbfkit.models import bolt, bolt_batch
from cbfkit.sweep import (
    CellMetrics,
    SchedulerError,
    SweepError,
    flatten,
    sweep,
)

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

GRID = {"hs": [1.0, 2.0], "estimator": ["quasi-static", "true"]}
SEEDS = [3]
FIXED = {"duration": 2.0}
TIMING = ("solve_time", "wall_time")  # wall-clock figures: never equal between two runs


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            host="127.0.0.1",
            dashboard_address=None,
            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
        )
    yield c.scheduler_address
    c.close()


@pytest.fixture(scope="module")
def reference(tmp_path_factory, cluster):
    """A batched sweep of 4 cells, the store the other tests compare with."""
    out = tmp_path_factory.mktemp("reference")
    ds = sweep("bolt", GRID, SEEDS, out=out, fixed=FIXED, scheduler=cluster, progress=False)
    return out, ds


def _compare(a, b) -> int:
    """Assert two result Datasets hold the same numbers (timings aside); variables compared."""
    names = [v for v in a.data_vars if not any(t in v for t in TIMING)]
    assert sorted(names) == sorted(v for v in b.data_vars if not any(t in v for t in TIMING))
    for v in names:
        if v == "batched":
            continue
        np.testing.assert_allclose(
            a[v].values.astype(float), b[v].values.astype(float), rtol=1e-6, err_msg=v
        )
    return len(names)


def test_cells_equal_single_runs(reference):
    """Every stored metric of every cell equals scenario.run with the cell's options."""
    _, ds = reference
    assert ds["done"].all() and ds["batched"].all()  # the Bolt's cells took the batched path
    assert list(ds["controller"].values) == ["nominal", "cbf"]
    assert dict(ds.sizes) == {"hs": 2, "estimator": 2, "seed": 1, "controller": 2}
    checked = 0
    for hs, estimator, seed in itertools.product(GRID["hs"], GRID["estimator"], SEEDS):
        report = bolt.scenario(hs=hs, estimator=estimator, seed=seed, **FIXED)
        per_ctrl, per_cell = flatten(CellMetrics(report.metrics, tuple(report.trajectories)))
        cell = ds.sel(hs=hs, estimator=estimator, seed=seed)
        for ctrl, leaves in per_ctrl.items():
            for name, value in leaves.items():
                if not any(t in name for t in TIMING):
                    got = float(cell[name].sel(controller=ctrl))
                    assert got == pytest.approx(value, rel=1e-6, nan_ok=True), name
                    checked += 1
        for name, value in per_cell.items():
            assert float(cell[name]) == pytest.approx(value, rel=1e-6), name
            checked += 1
    assert checked > 4 * 40
    assert "F_m_violation_time_fraction" in ds and "pto_band_rms_reduction" in ds
    attrs = {k: json.loads(v) for k, v in ds.attrs.items()}
    assert attrs["scenario"] == "bolt" and attrs["options"]["duration"] == 2.0
    assert attrs["grid"]["axes"] == [["hs", [1.0, 2.0]], ["estimator", ["quasi-static", "true"]]]
    assert attrs["grid"]["seeds"] == SEEDS
    assert "numpy" in attrs["versions"] and attrs["revision"]


def test_cell_equals_cbfkit_run_metrics_json(reference, tmp_path, capsys):
    """One cell against what `cbfkit run bolt` writes to metrics.json."""
    _, ds = reference
    code = cli_main(
        [
            "run",
            "bolt",
            "--duration",
            "2",
            "--hs",
            "2",
            "--seed",
            "3",
            "--estimator",
            "true",
            "--out",
            str(tmp_path),
            "--no-figures",
        ]
    )
    assert code == 0
    written = json.loads((tmp_path / "metrics.json").read_text())["metrics"]
    cell = ds.sel(hs=2.0, seed=3, estimator="true")
    for key in ("mean_power", "F_m_pto_band_rms", "F_m_violation_time_fraction", "F_m_del"):
        for ctrl in ("nominal", "cbf"):
            assert float(cell[key].sel(controller=ctrl)) == pytest.approx(
                written[ctrl][key], rel=1e-6
            )
    assert float(cell["power_loss_fraction"]) == pytest.approx(
        written["comparison"]["power_loss_fraction"], rel=1e-6
    )


def _assert_cell_equals_run(cell, report, rel=1e-6) -> int:
    """Every stored metric of ``cell`` (timings aside) equals ``report``'s; how many."""
    per_ctrl, per_cell = flatten(CellMetrics(report.metrics, tuple(report.trajectories)))
    checked = 0
    for ctrl, leaves in per_ctrl.items():
        for name, value in leaves.items():
            if not any(t in name for t in TIMING):
                got = float(cell[name].sel(controller=ctrl))
                assert got == pytest.approx(value, rel=rel, nan_ok=True), (ctrl, name)
                checked += 1
    for name, value in per_cell.items():
        assert float(cell[name]) == pytest.approx(value, rel=rel, nan_ok=True), name
        checked += 1
    return checked


def test_kalman_cells_batch_and_qp_backend_cells_run_singly(tmp_path, cluster):
    """The Kalman loop (the default estimator) batches; a QP backend does not: its cell runs by
    bolt.run beside the batched one. Both equal bolt.run in every metric."""
    ds = sweep(
        "bolt",
        {"solver": ["auto", "daqp"]},
        [1],
        out=tmp_path,
        fixed=FIXED,
        scheduler=cluster,
        progress=False,
        figures=False,
    )
    assert ds["batched"].values.tolist() == [[True], [False]]
    for solver in ("auto", "daqp"):
        report = bolt.scenario(solver=solver, seed=1, **FIXED)
        assert report.metrics["cbf"]["estimator"] == "kalman"
        assert _assert_cell_equals_run(ds.sel(solver=solver, seed=1), report) > 40
    assert float(ds["w_hat_rms_error"].sel(solver="auto", seed=1, controller="cbf")) > 0


def test_adaptive_kalman_sweep_equals_cbfkit_run(tmp_path, cluster):
    """adapt_k2 cells (each adapting its own stiffness, from a 20 % wrong k2) batched on the
    cluster: every metric equals bolt.run, and one cell what `cbfkit run bolt` writes."""
    fixed = {"duration": 34.0, "dt": 2e-3, "adapt_k2": True, "k2_error": 0.2}
    ds = sweep(
        "bolt",
        {"hs": [1.0, 2.0]},
        [1, 2],
        out=tmp_path / "sweep",
        fixed=fixed,
        scheduler=cluster,
        progress=False,
        figures=False,
    )
    # batched while the adaptation code is the one the batch reproduces (else run singly)
    assert (ds["batched"].values == bolt_batch.adaptation_reproduced()).all()
    k2 = ds["k2_estimate"].sel(controller="cbf").values
    assert np.all(k2 != bolt.Params().k2 * 1.2) and len(np.unique(k2)) == 4  # each adapted
    for hs, seed in itertools.product([1.0, 2.0], [1, 2]):
        report = bolt.scenario(hs=hs, seed=seed, **fixed)
        assert _assert_cell_equals_run(ds.sel(hs=hs, seed=seed), report) > 40
    args = ["run", "bolt", "--duration", "34", "--dt", "0.002", "--adapt-k2", "true"]
    args += [
        "--k2-error",
        "0.2",
        "--hs",
        "2",
        "--seed",
        "2",
        "--out",
        str(tmp_path / "run"),
        "--no-figures",
    ]
    assert cli_main(args) == 0
    written = json.loads((tmp_path / "run" / "metrics.json").read_text())["metrics"]
    cell = ds.sel(hs=2.0, seed=2)
    for key in ("mean_power", "F_m_pto_band_rms", "k2_estimate", "w_hat_rms_error"):
        assert float(cell[key].sel(controller="cbf")) == pytest.approx(
            written["cbf"][key], rel=1e-6
        )


def test_single_run_path_equals_batched(reference, tmp_path, cluster):
    _, ds = reference
    single = sweep(
        "bolt",
        GRID,
        SEEDS,
        out=tmp_path,
        fixed=FIXED,
        scheduler=cluster,
        batch=False,
        progress=False,
        figures=False,
    )
    assert not single["batched"].any()
    assert _compare(single, ds) > 40


def test_finished_store_returns_without_computing(reference):
    """A finished sweep does not even contact a scheduler: this address answers nobody."""
    out, ds = reference
    t0 = time.perf_counter()
    again = sweep(
        "bolt",
        GRID,
        SEEDS,
        out=out,
        fixed=FIXED,
        scheduler=f"tcp://127.0.0.1:{_free_port()}",
        progress=False,
    )
    assert time.perf_counter() - t0 < 30  # generous: it reads a store; no cell is run
    _compare(again, ds)
    assert (out / "heatmap_pto_band_rms_reduction.png").is_file()


def test_mismatched_store_is_refused(reference):
    out, _ = reference
    with pytest.raises(SweepError, match=r"holds a different sweep.*options.*duration"):
        sweep("bolt", GRID, SEEDS, out=out, fixed={"duration": 3.0}, progress=False)
    with pytest.raises(SweepError, match=r"holds a different sweep.*grid"):
        sweep("bolt", {**GRID, "hs": [1.0, 2.5]}, SEEDS, out=out, fixed=FIXED, progress=False)


def test_grid_errors(tmp_path):
    with pytest.raises(SweepError, match=r"no option 'height'.*'hs'"):
        sweep("bolt", {"height": [1.0]}, out=tmp_path)
    with pytest.raises(SweepError, match=r"option 'hs' takes a float.*got 'big'"):
        sweep("bolt", {"hs": ["1.0", "big"]}, out=tmp_path)
    with pytest.raises(SweepError, match=r"'seed' option|--seeds, not --grid"):
        sweep("bolt", {"seed": [1, 2]}, out=tmp_path)
    with pytest.raises(SweepError, match="repeats a value"):
        sweep("bolt", {"hs": [1.0, 1.0]}, out=tmp_path)
    assert not (tmp_path / "results.zarr").exists()  # nothing is created for a bad grid


def test_cli_errors(tmp_path, capsys):
    assert cli_main(["sweep", "bolt", "--grid", "hs=1,x", "--out", str(tmp_path)]) == 2
    assert "option 'hs' takes a float" in capsys.readouterr().err
    assert cli_main(["sweep", "bolt", "--grid", "depth=1", "--out", str(tmp_path)]) == 2
    assert "has no option 'depth'" in capsys.readouterr().err
    assert cli_main(["sweep", "bolt", "--grid", "hs=1", "--seeds", "3-1", "--out", "x"]) == 2
    assert "bad seed list '3-1'" in capsys.readouterr().err
    assert cli_main(["sweep", "bolt", "--grid", "hs=1"]) == 2
    assert "--out DIR is required" in capsys.readouterr().err
    assert cli_main(["sweep", "nosuch", "--grid", "hs=1", "--out", str(tmp_path)]) == 2
    assert "unknown scenario 'nosuch'" in capsys.readouterr().err


def test_unreachable_scheduler_is_an_error(tmp_path):
    address = f"tcp://127.0.0.1:{_free_port()}"
    with pytest.raises(SchedulerError, match=r"cannot reach the Dask scheduler at .*127\.0\.0\.1"):
        sweep("bolt", GRID, [0], out=tmp_path, fixed=FIXED, scheduler=address, timeout=1.0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _done(out: Path) -> int:
    import zarr

    try:
        return int(np.sum(zarr.open_group(str(out / "results.zarr"), mode="r")["done"][...]))
    except Exception:
        return 0


def test_sigkill_and_resume(reference, tmp_path, cluster):
    """Kill -9 a sweep (its whole process group) once some cells are stored; the same sweep
    again completes the store, equal to a clean sweep."""
    out = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-m",
        "cbfkit.cli",
        "sweep",
        "bolt",
        "--grid",
        "hs=1.0,2.0",
        "--grid",
        "estimator=quasi-static,true",
        "--seeds",
        "3",
        "--duration",
        "2.0",
        "--out",
        str(out),
        "--no-batch",
        "--workers",
        "1",
        "--quiet",
        "--no-figures",
    ]
    # cwd: `python -m` puts the working folder first on sys.path; from the repository root the
    # source tree's cbfkit/ (without models/) would shadow the installed package
    proc = subprocess.Popen(
        cmd,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        cwd=tmp_path,
    )
    try:
        deadline = time.monotonic() + 120
        while _done(out) < 1 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    stored = _done(out)
    assert 1 <= stored < 4, f"killed with {stored} of 4 cells stored"
    resumed = sweep(
        "bolt",
        GRID,
        SEEDS,
        out=out,
        fixed=FIXED,
        scheduler=cluster,
        batch=False,
        progress=False,
        figures=False,
    )
    assert resumed["done"].all()
    _compare(resumed, reference[1])


def _start(args: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "distributed.cli." + args[0], *args[1:]],
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
        cwd=log.parent,  # not the repository root (see test_sigkill_and_resume)
    )


def test_scheduler_and_workers_as_processes(reference, tmp_path):
    """`dask scheduler` and `dask worker` started as processes on 127.0.0.1."""
    sched_file = tmp_path / "scheduler.json"
    port = _free_port()
    procs = [
        _start(
            [
                "dask_scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
                "--no-dashboard",
                "--dashboard-address",
                "127.0.0.1:0",
                "--scheduler-file",
                str(sched_file),
            ],
            tmp_path / "s.log",
        )
    ]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert sched_file.exists(), (tmp_path / "s.log").read_text()
        address = json.loads(sched_file.read_text())["address"]
        assert address == f"tcp://127.0.0.1:{port}"
        procs.append(
            _start(
                [
                    "dask_worker",
                    address,
                    "--nworkers",
                    "1",
                    "--nthreads",
                    "1",
                    "--host",
                    "127.0.0.1",
                    "--no-dashboard",
                    "--dashboard-address",
                    "127.0.0.1:0",
                ],
                tmp_path / "w.log",
            )
        )
        ds = sweep(
            "bolt",
            GRID,
            SEEDS,
            out=tmp_path / "remote",
            fixed=FIXED,
            scheduler=address,
            timeout=60.0,
            progress=False,
            figures=False,
        )
        assert ds["batched"].all()
        _compare(ds, reference[1])
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)


def test_added_mass_sweep(tmp_path, cluster):
    """The m1-error scenario: its zero-error cell is bolt.run's; its sweep equals its runs; the
    paper's filter has no m1 in its rows (so an added-mass error reaches only the plant)."""
    from cbfkit.models import bolt_batch

    scen = bolt_batch.added_mass
    ds = sweep(
        "cbfkit.models.bolt_batch:added_mass", {"m1_error": [0.0, 0.3]}, [2], out=tmp_path,
        fixed=FIXED, scheduler=cluster, progress=False, figures=False,
    )  # fmt: skip
    assert ds["batched"].all()
    plain = bolt.scenario(estimator="quasi-static", seed=2, **FIXED).metrics
    off = scen(m1_error=0.3, seed=2, **FIXED).metrics
    for key in ("mean_power", "F_m_pto_band_rms", "F_m_violation_time_fraction", "F_m_del"):
        for ctrl in ("nominal", "cbf"):
            got = ds[key].sel(seed=2, controller=ctrl)
            assert float(got.sel(m1_error=0.0)) == pytest.approx(plain[ctrl][key], rel=1e-6)
            assert float(got.sel(m1_error=0.3)) == pytest.approx(off[ctrl][key], rel=1e-6)
    assert off["cbf"]["mean_power"] != pytest.approx(plain["cbf"]["mean_power"], rel=1e-3)
    assert float(ds["params_m1"].sel(m1_error=0.3, seed=2)) == pytest.approx(1.3 * 221e3)
    rng = np.random.default_rng(5)
    a = bolt.safety_filter(bolt.Params())
    b = bolt.safety_filter(bolt.Params(m1=1.5 * 221e3))
    for x in rng.normal(size=(5, 4)) * [0.5, 0.5, 1.0, 1.0]:
        for ga, gb in zip(a.constraints(x), b.constraints(x), strict=True):
            np.testing.assert_allclose(ga, gb, rtol=1e-14)
    with pytest.raises(cbfkit.ParameterError, match="m1_error must be a finite number > -1"):
        scen(m1_error=-1.5, **FIXED)


def test_progress_line():
    import io

    from cbfkit.sweep.progress import Progress

    out = io.StringIO()
    bar = Progress(10, done=4, stream=out, every=0.0)
    time.sleep(0.05)
    bar.update(3)
    line = out.getvalue().strip()
    assert "7/10 cells (4 from the store)" in line
    assert re.search(r"\| \d+\.\d\d cells/s \| elapsed 00:00 \| ETA \d\d:\d\d", line), line
    bar.update(3)
    assert out.getvalue().strip().splitlines()[-1].endswith("ETA 00:00")


def test_plan_gives_every_worker_the_same_number_of_tasks(monkeypatch):
    """128 cells of 600 s on 2 workers: two tasks of 64 while 64 fit a task's memory; when
    only 55 fit, four tasks of 32 (two rounds of both workers), never three (one idle)."""
    from cbfkit.sweep.grid import Grid
    from cbfkit.sweep.runner import _plan

    g = Grid.build(
        bolt.scenario, {"hs": [1.0, 2.0], "tp": [8.0, 11.0]}, range(32), {"duration": 600.0}
    )
    todo = list(g.index())
    defaults = bolt.scenario.defaults()
    sizes = [len(t) for t in _plan(bolt.scenario, g, todo, defaults, True, None, 2)]
    assert sizes == [64, 64]
    monkeypatch.setattr(bolt_batch, "TASK_MEMORY", 55 * 12 * 600_001)
    sizes = [len(t) for t in _plan(bolt.scenario, g, todo, defaults, True, None, 2)]
    assert sizes == [32, 32, 32, 32]
    assert [len(t) for t in _plan(bolt.scenario, g, todo, defaults, True, 50, 2)] == [43, 43, 42]
    single = _plan(bolt.scenario, g, todo[:3], defaults, False, None, 2)
    assert single == [[i] for i in todo[:3]]

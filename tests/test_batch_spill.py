"""Records in files (simulate_batch's spill=) and members sharing one disturbance record:
equal to the batch in memory, and the Bolt's spilled cells equal bolt.run."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import cbfkit
from cbfkit.models import bolt, bolt_batch, waves
from cbfkit.sim.batch import SpilledRecord, simulate_batch

P = bolt.Params()


def test_spilled_record_reads_back_each_member(tmp_path):
    """Rows written one at a time through buffers of 3 rows read back per member exactly."""
    rng = np.random.default_rng(1)
    data = rng.standard_normal((10, 4, 2))
    rec = SpilledRecord(tmp_path / "r.bin", 10, 4, (2,), chunk=3)
    for k in range(10):
        rec[k] = data[k]
    for i in range(4):
        np.testing.assert_array_equal(rec.column(i), data[:, i])
    codes = SpilledRecord(tmp_path / "s.bin", 5, 3, (), np.int8, chunk=2)
    for k in range(5):
        codes[k] = np.array([k, -k, 1], dtype=np.int8)
    assert codes.column(1).tolist() == [0, -1, -2, -3, -4]
    rec.close()
    assert not (tmp_path / "r.bin").exists()


def test_spilled_and_shared_disturbance_batch_equals_the_batch_in_memory(tmp_path):
    """Nominal and CBF members on two seas, sharing each sea's record (disturbance_index) and
    their records in files: every member equals the batch in memory."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seas = [
            waves.irregular_sea(waves.SeaState(hs, 10.0), 2.0, 1e-3, seed=s, k1=P.k1)
            for hs, s in ((1.5, 0), (2.5, 1))
        ]
    flt = bolt.safety_filter(P)
    nominal = bolt_batch._nominal_batch(P)
    force = np.stack([s.force for s in seas], axis=1)
    args = (bolt.plant(P), [nominal, flt], bolt.equilibrium(P), 2.0, 1e-3)
    memory = simulate_batch(*args, disturbance=np.hstack([force, force]), groups=[0, 0, 1, 1])
    spilled = simulate_batch(
        *args,
        disturbance=force,
        disturbance_index=[0, 1, 0, 1],
        groups=[0, 0, 1, 1],
        spill=tmp_path,
    )
    assert isinstance(spilled.x, SpilledRecord) and spilled.w.shape == (2000, 2, 1)
    for i in range(4):
        a, b = memory.member(i), spilled.member(i)
        for name in ("x", "u", "u_nominal", "w"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert list(a.status) == list(b.status)
    assert np.any(memory.member(2).u != memory.member(0).u)  # the filter acted
    spilled.close()
    assert not list(tmp_path.iterdir())
    with pytest.raises(cbfkit.DimensionError, match=r"disturbance_index must index the 2"):
        simulate_batch(
            *args, disturbance=force, disturbance_index=[0, 1, 2, 1], groups=[0, 0, 1, 1]
        )
    with pytest.raises(cbfkit.ParameterError, match="spill must be an existing folder"):
        simulate_batch(*args, disturbance=force, disturbance_index=[0, 1, 0, 1],
                       groups=[0, 0, 1, 1], spill=tmp_path / "nowhere")  # fmt: skip


def test_cells_with_records_in_files_equal_bolt_run(monkeypatch):
    """With no room for the records in memory the batched Kalman cells spill them to files:
    every metric still equals bolt.run's, and the temporary files are gone."""
    import glob
    import tempfile

    monkeypatch.setattr(bolt_batch, "TASK_MEMORY", 1)
    cells = [
        {**bolt.scenario.defaults(), "duration": 3.0, "hs": hs, "seed": seed}
        for hs, seed in ((1.0, 5), (2.0, 6))
    ]
    before = set(glob.glob(f"{tempfile.gettempdir()}/cbfkit-batch-*"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = bolt_batch.run_batch(cells)
        runs = [bolt.run(**c) for c in cells]
    assert set(glob.glob(f"{tempfile.gettempdir()}/cbfkit-batch-*")) == before
    for cell, run in zip(got, runs, strict=True):
        assert cell is not None
        for ctrl in ("nominal", "cbf"):
            for key, value in run.metrics[ctrl].items():
                if isinstance(value, float) and key != "wall_time_s":
                    assert cell.metrics[ctrl][key] == pytest.approx(value, rel=1e-6, nan_ok=True)
        assert cell.metrics["comparison"] == pytest.approx(run.metrics["comparison"], rel=1e-6)

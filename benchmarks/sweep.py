"""Sweeps: a batched ``cbfkit sweep`` against its cells one by one with ``cbfkit run``.

    python -m benchmarks.sweep speed     128 cells (2 Hs x 2 Tp x 32 seeds, 60 s, nominal and
                                         CBF): the sweep's wall time against the one-by-one
                                         time of `cbfkit run`, measured on a subset of cells
                                         and extrapolated to 128; once for each --estimator
                                         (default: kalman, the default of `cbfkit run bolt`,
                                         and quasi-static, the paper's controller)
    python -m benchmarks.sweep memory    peak memory (sum of the resident sizes of the sweep's
                                         process tree, sampled every 0.2 s) of a 128-cell
                                         sweep of 600 s runs (the default estimator)
    python -m benchmarks.sweep scaling   wall time against the number of cells (one worker
                                         count) and against the number of Dask workers (one
                                         cell count); writes sweep_scaling.png
    python -m benchmarks.sweep all       the three

Every sweep runs as its own ``cbfkit sweep`` process into a fresh folder, as a user would run
it; its time includes starting the local Dask cluster. Every Bolt loop batches (the Kalman
loop too: sensors, estimator and margins vectorised over the cells), so both estimators are
timed. Results go to ``benchmarks/results/sweep*.{csv,md,png}``.
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"
SPEED_GRID = ["--grid", "hs=1.0,2.0", "--grid", "tp=8.0,11.0", "--seeds", "0-31"]
#: The estimator of the scaling runs (the speed and memory parts take theirs as arguments).
FIXED = ["--estimator", "quasi-static"]


def _sweep_cmd(
    out: Path, grid: list[str], duration: float, extra: list[str], fixed: list[str] = FIXED
) -> list[str]:
    return [
        sys.executable,
        "-m",
        "cbfkit.cli",
        "sweep",
        "bolt",
        *grid,
        "--duration",
        str(duration),
        *fixed,
        "--out",
        str(out),
        "--quiet",
        *extra,
    ]


def _tree_rss(proc: Any) -> int:
    """Resident bytes of ``proc`` and all its descendants now."""
    import psutil

    total = 0
    try:
        procs = [proc, *proc.children(recursive=True)]
    except psutil.NoSuchProcess:
        return 0
    for p in procs:
        try:
            total += p.memory_info().rss
        except psutil.NoSuchProcess:
            pass
    return total


def _timed(cmd: list[str], sample_memory: bool = False) -> tuple[float, int]:
    """Run ``cmd``; its wall time [s] and, when asked, the peak RSS of its process tree [B]."""
    import psutil

    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peak = 0
    if sample_memory:
        ps = psutil.Process(proc.pid)
        stop = threading.Event()

        def sample() -> None:
            nonlocal peak
            while not stop.is_set():
                peak = max(peak, _tree_rss(ps))
                stop.wait(0.2)

        th = threading.Thread(target=sample, daemon=True)
        th.start()
    _, err = proc.communicate()
    wall = time.perf_counter() - t0
    if sample_memory:
        stop.set()
        th.join()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{err[-3000:]}")
    return wall, peak


def _header() -> str:
    load = os.getloadavg()
    return (
        f"{_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}, "
        f"{platform.platform()}, {os.cpu_count()} CPUs, load average at the end "
        f"{load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1 / 5 / 15 min): the machine was "
        "shared with other sessions, so these are timings under load"
    )


def speed(subset: int, duration: float, estimator: str) -> tuple[list[str], list[Any]]:
    """The 128-cell target: batched sweep against `cbfkit run` one by one (extrapolated)."""
    tmp = Path(tempfile.mkdtemp(prefix="cbfkit-bench-sweep-"))
    fixed = ["--estimator", estimator]
    one: list[float] = []
    hs_tp_seed = [(hs, tp, s) for s in range(32) for hs in (1.0, 2.0) for tp in (8.0, 11.0)]

    def one_by_one(cells: list[tuple[float, float, int]]) -> None:
        for hs, tp, seed in cells:
            cmd = [sys.executable, "-m", "cbfkit.cli", "run", "bolt", "--duration",
                   str(duration), "--hs", str(hs), "--tp", str(tp), "--seed", str(seed), *fixed,
                   "--out", str(tmp / f"run{len(one)}")]  # fmt: skip
            one.append(_timed(cmd)[0])

    # half the single runs before the sweep, half after: a load that changes during the
    # benchmark is shared by both sides of the ratio
    one_by_one(hs_tp_seed[: subset // 2])
    sweep_cmd = _sweep_cmd(tmp / "sweep", SPEED_GRID, duration, [], fixed)
    wall, peak = _timed(sweep_cmd, sample_memory=True)
    one_by_one(hs_tp_seed[subset // 2 : subset])
    again, _ = _timed(sweep_cmd)
    per_cell = statistics.median(one)
    ratio = 128 * per_cell / wall
    rows = [
        (estimator, "cbfkit run, one cell (median of the subset)", f"{per_cell:.2f} s",
         f"{subset} cells, half before and half after the sweep: "
         + ", ".join(f"{t:.2f}" for t in one)),
        (estimator, "cbfkit run x 128, extrapolated", f"{128 * per_cell:.0f} s",
         "128 x the median"),
        (estimator, "cbfkit sweep, 128 cells (batched, 2 local workers)", f"{wall:.1f} s",
         f"peak RSS of the process tree {peak / 2**20:.0f} MiB"),
        (estimator, "speed-up", f"{ratio:.1f}x", "target >= 20x"),
        (estimator, "the same sweep again (finished store)", f"{again:.1f} s",
         "computes nothing"),
    ]  # fmt: skip
    lines = [
        f"### 128 cells of {duration:g} s, --estimator {estimator} (2 Hs x 2 Tp x 32 seeds, "
        "nominal and CBF)",
        "",
        "| what | value | note |",
        "|---|---|---|",
        *(f"| {a} | {b} | {c} |" for _, a, b, c in rows),
        "",
        f"Commands: `cbfkit run bolt --duration {duration:g} --hs HS --tp TP --seed S "
        f"--estimator {estimator} --out DIR` per cell; `cbfkit sweep bolt "
        f"{' '.join(SPEED_GRID)} --duration {duration:g} --estimator {estimator} --out DIR "
        "--quiet`.",
        "",
    ]
    return lines, rows


def memory(duration: float, estimator: str) -> list[str]:
    """Peak memory of a 128-cell sweep of ``duration`` s runs."""
    tmp = Path(tempfile.mkdtemp(prefix="cbfkit-bench-sweep-mem-"))
    fixed = ["--estimator", estimator]
    cmd = _sweep_cmd(tmp / "sweep", SPEED_GRID, duration, ["--no-figures"], fixed)
    wall, peak = _timed(cmd, sample_memory=True)
    rows = [(f"{duration:g}", "128", estimator, f"{peak / 2**20:.0f}", f"{wall:.0f}")]
    _write_csv(
        "sweep_memory.csv", ["duration_s", "cells", "estimator", "peak_rss_MiB", "wall_s"], rows
    )
    return [
        f"### Peak memory, 128 cells of {duration:g} s (--estimator {estimator})",
        "",
        "| cells | duration [s] | estimator | peak RSS of the process tree [MiB] | wall [s] |",
        "|---|---|---|---|---|",
        f"| 128 | {duration:g} | {estimator} | {peak / 2**20:.0f} | {wall:.0f} |",
        "",
        f"Command: `cbfkit sweep bolt {' '.join(SPEED_GRID)} --duration {duration:g} "
        f"--estimator {estimator} --out DIR --quiet --no-figures`, its process tree (driver, "
        "nannies and 2 worker processes) sampled every 0.2 s with psutil; target: at most "
        "2048 MiB. Records beyond a task's memory budget go to temporary files (read back one "
        "cell at a time for its metrics), so the peak does not grow with the duration.",
    ]


def scaling(duration: float, cells: list[int], workers: list[int], at: int) -> list[str]:
    """Wall time against cells (2 workers) and against workers (``at`` cells)."""
    tmp = Path(tempfile.mkdtemp(prefix="cbfkit-bench-sweep-scale-"))
    by_cells = []
    for n in cells:
        grid = ["--grid", "hs=1.0,2.0", "--seeds", f"0-{n // 2 - 1}"]
        wall, _ = _timed(_sweep_cmd(tmp / f"c{n}", grid, duration, ["--workers", "2"]))
        by_cells.append((n, wall))
    by_workers = []
    for w in workers:
        grid = ["--grid", "hs=1.0,2.0", "--seeds", f"0-{at // 2 - 1}"]
        wall, _ = _timed(_sweep_cmd(tmp / f"w{w}", grid, duration, ["--workers", str(w)]))
        by_workers.append((w, wall))
    rows = [("cells", n, 2, f"{t:.2f}") for n, t in by_cells]
    rows += [("workers", at, w, f"{t:.2f}") for w, t in by_workers]
    _write_csv("sweep_scaling.csv", ["vary", "cells", "workers", "wall_s"], rows)
    _plot(by_cells, by_workers, duration, at)
    return [
        f"### Scaling ({duration:g} s cells; figure `sweep_scaling.png`)",
        "",
        "| cells | workers | wall [s] | per cell [s] |",
        "|---|---|---|---|",
        *(f"| {n} | 2 | {t:.1f} | {t / n:.3f} |" for n, t in by_cells),
        *(f"| {at} | {w} | {t:.1f} | {t / at:.3f} |" for w, t in by_workers),
    ]


def _plot(by_cells, by_workers, duration: float, at: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    n, t = zip(*by_cells, strict=True)
    a.plot(n, t, "o-", label="cbfkit sweep (batched, 2 workers)")
    a.set_xscale("log", base=2)
    a.set_xlabel("cells")
    a.set_ylabel("wall time [s]")
    a.set_title(f"{duration:g} s cells, nominal and CBF", fontsize=9)
    a.grid(alpha=0.3)
    a.legend(fontsize=8)
    w, tw = zip(*by_workers, strict=True)
    b.plot(w, tw, "o-", color="C1")
    b.set_xlabel("local Dask workers (2 CPUs)")
    b.set_ylabel("wall time [s]")
    b.set_xticks(list(w))
    b.set_title(f"{at} cells of {duration:g} s", fontsize=9)
    b.grid(alpha=0.3)
    fig.suptitle("cbfkit sweep scaling on this machine (shared: timings under load)", fontsize=10)
    fig.tight_layout()
    fig.savefig(RESULTS / "sweep_scaling.png", dpi=120)
    plt.close(fig)


def _write_csv(name: str, header: list[str], rows: list[Any]) -> None:
    RESULTS.mkdir(exist_ok=True)
    with (RESULTS / name).open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def main(argv: list[str] | None = None) -> int:
    """Run the chosen parts; write ``benchmarks/results/sweep.md`` (appending to its parts)."""
    p = argparse.ArgumentParser(prog="python -m benchmarks.sweep", description=__doc__)
    p.add_argument("part", choices=["speed", "memory", "scaling", "all"])
    p.add_argument("--subset", type=int, default=4, help="cbfkit run cells timed (speed)")
    p.add_argument("--duration", type=float, default=60.0, help="cell length of speed [s]")
    p.add_argument("--memory-duration", type=float, default=600.0)
    p.add_argument(
        "--estimators",
        default="kalman,quasi-static",
        help="the --estimator of each speed measurement (the first also for memory)",
    )
    p.add_argument("--scaling-duration", type=float, default=20.0)
    p.add_argument("--cells", default="8,16,32,64,128")
    p.add_argument("--workers", default="1,2,3")
    p.add_argument("--at", type=int, default=64, help="cells of the workers scaling")
    args = p.parse_args(argv)
    parts = ["speed", "memory", "scaling"] if args.part == "all" else [args.part]
    for part in parts:
        estimators = args.estimators.split(",")
        if part == "speed":
            lines, rows = [], []
            for estimator in estimators:
                more, more_rows = speed(args.subset, args.duration, estimator)
                lines += more
                rows += more_rows
            _write_csv("sweep_speed.csv", ["estimator", "what", "value", "note"], rows)
        elif part == "memory":
            lines = memory(args.memory_duration, estimators[0])
        else:
            lines = scaling(
                args.scaling_duration,
                [int(c) for c in args.cells.split(",")],
                [int(w) for w in args.workers.split(",")],
                args.at,
            )
        text = "\n".join([*lines, "", _header(), "", ""])
        print(text)
        (RESULTS / f"sweep_{part}.md").write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

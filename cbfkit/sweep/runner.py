"""``cbfkit.sweep.sweep``: run a scenario over a grid of options and seeds into a zarr store.

Flow: the grid's cells are checked against the scenario's options; the store in
``out/results.zarr`` is created, or opened and checked against this sweep; the cells it has
not finished are sent to a Dask cluster (:mod:`cbfkit.sweep.cluster`) as tasks; each task's
cells are written to the store as the task completes (:mod:`cbfkit.sweep.store`); heatmaps
are drawn at the end (:mod:`cbfkit.sweep.figures`).

A task is either one cell, run by the scenario's own ``run`` (what ``cbfkit run NAME`` does),
or, when the scenario has a batched runner (``Scenario.run_batch``) that supports the cells,
many cells at once in one vectorised closed loop. A batched runner may declare
``supports(options) -> bool`` (cells it cannot do go to ``run`` one by one) and
``max_cells(options) -> int`` (how many cells fit in one task's memory).
"""

from __future__ import annotations

import datetime as _dt
import functools
import json
import math
import platform
import subprocess
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..errors import CBFKitWarning
from ..scenario import Report, Scenario
from .cluster import dask_client
from .grid import Grid, SweepError
from .progress import Progress
from .results import CellMetrics
from .store import Store, open_results

__all__ = ["MIN_BATCH", "run_cells", "sweep"]

#: Fewest cells a batched task gets by default (when there are that many): a vectorised loop's
#: per-step cost hardly grows with its width, so a narrow one is slower than single runs.
MIN_BATCH = 16


@functools.lru_cache(maxsize=8)
def _load(name: str) -> Scenario:
    from ..cli import load_scenario

    return load_scenario(name)


def _scenario(ref: str | Scenario) -> Scenario:
    return _load(ref) if isinstance(ref, str) else ref


def _as_cell(result: Any, batched: bool) -> CellMetrics:
    if isinstance(result, CellMetrics):
        return result
    if isinstance(result, Report):
        return CellMetrics(result.metrics, tuple(result.trajectories), batched)
    raise SweepError(
        f"a batched runner returned a {type(result).__name__}; it must return a "
        "cbfkit.sweep.CellMetrics, a cbfkit.Report or None per cell."
    )


def run_cells(
    ref: str | Scenario, cells: Sequence[Mapping[str, Any]], batch: bool
) -> list[CellMetrics]:
    """Run ``cells`` (full option sets) of a scenario: the work of one task, on a worker.

    With ``batch``, the scenario's batched runner takes the cells it supports at once; it
    returns None for a cell it cannot do, which then runs by the scenario's ``run``.
    """
    scen = _scenario(ref)
    results: list[CellMetrics | None] = [None] * len(cells)
    if batch and scen.run_batch is not None and cells:
        got = list(scen.run_batch([dict(c) for c in cells]))
        if len(got) != len(cells):
            raise SweepError(
                f"the batched runner of {scen.name!r} returned {len(got)} results for "
                f"{len(cells)} cells."
            )
        results = [None if r is None else _as_cell(r, True) for r in got]
    out = []
    for options, res in zip(cells, results, strict=True):
        if res is None:
            report = scen.run(**options)  # the same call as `cbfkit run NAME` makes
            res = CellMetrics(report.metrics, tuple(report.trajectories), False)
            del report  # the trajectories go now: a cell keeps only its metrics
        out.append(res)
    return out


def _git_revision() -> str:
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown (not a git checkout)"
    return rev + ("+dirty" if dirty else "")


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    from ..cli import _versions as run_versions

    out = run_versions()
    for pkg in ("dask", "distributed", "zarr"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            pass
    return out


def _plan(
    scen: Scenario,
    grid: Grid,
    todo: Sequence[tuple[int, ...]],
    defaults: Mapping[str, Any],
    batch: bool,
    batch_size: int | None,
    workers: int,
) -> list[list[tuple[int, ...]]]:
    """Tasks: lists of cell indices (one cell each unless the batched runner takes them)."""
    runner = scen.run_batch if batch else None
    if runner is None:
        return [[i] for i in todo]
    supports = getattr(runner, "supports", None)
    batched: list[tuple[int, ...]] = []
    single: list[tuple[int, ...]] = []
    for i in todo:
        ok = supports is None or supports(grid.options(i, defaults))
        (batched if ok else single).append(i)
    tasks: list[list[tuple[int, ...]]] = [[i] for i in single]
    if not batched:
        return tasks
    if batch_size is None:
        # spread over the workers, but not into batches too narrow to pay for the per-step
        # overhead of a vectorised loop; at most what the runner says fits in memory
        size = max(math.ceil(len(batched) / max(1, workers)), MIN_BATCH)
        max_cells = getattr(runner, "max_cells", None)
        if max_cells is not None:
            size = min(size, min(max_cells(grid.options(i, defaults)) for i in batched))
    else:
        size = batch_size
    size = max(1, size)
    n_tasks = math.ceil(len(batched) / size)
    if batch_size is None and n_tasks > workers:
        # a whole number of rounds of the workers: no round with workers idle (3 tasks on 2
        # workers finish after two tasks' time, 4 smaller ones sooner)
        n_tasks = min(len(batched), math.ceil(n_tasks / workers) * workers)
    size = math.ceil(len(batched) / n_tasks)  # even tasks
    tasks += [batched[k : k + size] for k in range(0, len(batched), size)]
    return tasks


def sweep(
    scenario: str | Scenario,
    grid: Mapping[str, Sequence[Any]] | None = None,
    seeds: Sequence[int] | None = None,
    *,
    out: str | Path,
    fixed: Mapping[str, Any] | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
    batch: bool = True,
    batch_size: int | None = None,
    figures: bool = True,
    progress: bool = True,
    timeout: float = 10.0,
) -> Any:
    """Run ``scenario`` on every cell of ``grid`` x ``seeds``; results in ``out/results.zarr``.

    Args:
        scenario: A :class:`cbfkit.Scenario`, or a name as ``cbfkit run`` takes it (built-in,
            ``file.py:ATTR``, ``module:ATTR``; workers load it by that name).
        grid: Option name -> values, one dimension each (values as the option's type, or
            strings as on the command line).
        seeds: Values of the scenario's ``seed`` option (default: its default seed only).
        out: Output folder; the store is ``out/results.zarr``, the heatmaps ``out/*.png``.
        fixed: Other options, one value for every cell (the rest keep their defaults).
        scheduler: Address of a running Dask scheduler; default: local worker processes.
        workers: Local worker processes (default: the CPU count).
        batch: Use the scenario's batched runner where it applies.
        batch_size: Cells per batched task (default: the cells spread evenly over the
            workers, at most what the runner's ``max_cells`` allows).
        figures: Draw the heatmaps (needs matplotlib).
        progress: Show the progress line on stderr.
        timeout: Seconds to wait for a given scheduler and its workers [s].

    Returns:
        The results as an ``xarray.Dataset`` (what :func:`open_results` reads).

    Raises:
        SweepError: an unknown option, a bad value, a store holding a different sweep, or a
            cell that failed (its options and the error; the cells done so far stay stored).
        SchedulerError: ``scheduler`` does not answer or has no workers.
    """
    scen = _scenario(scenario)
    ref: str | Scenario = scenario
    g = Grid.build(scen, dict(grid or {}), seeds, fixed)
    defaults = scen.defaults()
    common = {k: v for k, v in {**defaults, **g.fixed}.items() if k not in dict(g.axes)}
    common.pop("seed", None)
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    attrs = {
        "scenario": g.scenario,
        "grid": g.describe(),
        "options": common,
        "description": scen.description,
        "versions": _versions(),
        "revision": _git_revision(),
        "machine": {"platform": platform.platform(), "processor": platform.machine()},
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    store = Store(folder / "results.zarr", g, attrs)
    done = store.done()
    todo = [i for i in g.index() if not done[i]]
    computed = 0
    if todo:
        bar = Progress(len(g), len(g) - len(todo), enabled=progress)
        with dask_client(scheduler, workers, timeout) as client:
            n_workers = max(1, len(client.scheduler_info(n_workers=-1).get("workers", {})))
            tasks = _plan(scen, g, todo, defaults, batch, batch_size, n_workers)
            computed = _execute(client, ref, g, defaults, tasks, batch, store, bar)
        bar.close()
    ds = open_results(folder)
    _warn_versions(ds, attrs)
    if figures:
        from .figures import heatmaps

        heatmaps(ds, folder, redraw=computed > 0)
    return ds


def _execute(client, ref, grid, defaults, tasks, batch, store, bar) -> int:
    from distributed import as_completed

    futures = {}
    for task in tasks:
        cells = [grid.options(i, defaults) for i in task]
        fut = client.submit(run_cells, ref, cells, batch, pure=False)
        futures[fut] = (task, cells)
    computed = 0
    for fut in as_completed(list(futures)):
        task, cells = futures[fut]
        try:
            results = fut.result()
        except Exception as exc:
            for other in futures:
                other.cancel()
            where = cells[0] if len(cells) == 1 else f"one of {len(cells)} cells, first {cells[0]}"
            raise SweepError(
                f"a cell failed ({where}): {type(exc).__name__}: {exc}. The {computed} cells "
                "finished before it are in the store; fix the option values and run the same "
                "sweep again to compute the rest."
            ) from exc
        store.write(task, results)
        computed += len(task)
        bar.update(len(task))
    return computed


def _warn_versions(ds: Any, attrs: Mapping[str, Any]) -> None:
    stored = ds.attrs.get("versions")
    now = json.dumps(attrs["versions"], sort_keys=True, default=str)
    if stored is not None and stored != now:
        warnings.warn(
            "the store's cells were computed with other package versions than this run's "
            f"(store: {stored}; now: {now}).",
            CBFKitWarning,
            stacklevel=3,
        )

"""The ``cbfkit`` command.

    cbfkit run NAME [options] [--out DIR]    run a scenario, write figures, metrics, trajectories
    cbfkit run NAME --help                   the scenario's options and their defaults
    cbfkit list                              built-in scenarios
    cbfkit solvers                           solvers usable here
    cbfkit --version                         the installed version

``NAME`` is a built-in scenario (``cbfkit.models.NAME``), a file ``path/to/file.py:ATTR`` or a
module ``package.module:ATTR`` whose ``ATTR`` is a :class:`cbfkit.Scenario` (``ATTR`` defaults
to ``scenario``).

**Adding a subcommand** is one entry in :data:`COMMANDS`: its name, a handler
``handler(argv) -> exit status`` that parses its own arguments (import heavy modules inside it,
so ``cbfkit --help`` stays fast), and one line of help. Errors a handler raises are reported
here, the same way for every subcommand: :class:`UsageError` as a one-line message with exit
status 2, any other exception as one line with exit status 1, Ctrl-C as one line with exit
status 130; ``--traceback`` anywhere on the line prints the full trace as well.

What ``cbfkit run`` guarantees about its output folder:

- it is checked before anything is simulated: an existing non-empty folder is refused unless
  ``--force`` (which replaces cbfkit's files in it and keeps the others), a path that is a
  file or cannot be written is a one-line error;
- the default name ``cbfkit-run-NAME-DATE-TIME`` never collides: a name already taken, even
  by a run started in the same second, gets a suffix ``-2``, ``-3``, ...;
- everything is written to a hidden temporary folder beside it and moved into place at the
  end (``metrics.json`` last), so an interrupted or failed run never leaves a folder that
  looks complete;
- on Ctrl-C the part of the run computed so far is saved and marked partial (``PARTIAL`` and
  ``"partial": true`` in ``metrics.json``) when the simulation handed it over, else nothing is
  written; the one line printed says which.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib
import importlib.util
import json
import os
import platform
import shutil
import sys
import tempfile
import traceback
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

from .errors import CBFKitError
from .scenario import Report, Scenario, bounds_json, format_table, jsonable, save_trajectory

__all__ = ["BUILTIN", "COMMANDS", "Command", "UsageError", "load_scenario", "main"]

BUILTIN = ("bolt", "acc", "robot", "cartpole", "flexjoint")

#: Exit status after Ctrl-C (128 + SIGINT), as a shell reports it.
EXIT_INTERRUPTED = 130
#: Exit status when the reader of the output closed it early (128 + SIGPIPE).
EXIT_BROKEN_PIPE = 141


class UsageError(CBFKitError):
    """A command-line mistake (exit status 2)."""


# --- finding a scenario --------------------------------------------------------------------------


class _Loaded(NamedTuple):
    """A scenario and the file it was defined in (for file:line in error messages)."""

    scenario: Scenario
    source: Path | None  # resolved path of the defining file
    shown: str  # that path as the user gave it (or as short as it goes)
    user: bool  # a user's scenario, not a built-in


def _shown(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def _load_file(given: str, attr: str) -> _Loaded:
    path = Path(given)
    if not path.is_file():
        raise UsageError(f"scenario file {str(path)!r} does not exist.")
    source = path.resolve()
    name = f"cbfkit_user_{path.stem}"
    spec = importlib.util.spec_from_file_location(name, source)
    if spec is None or spec.loader is None:
        raise UsageError(f"cannot import {str(path)!r} as a Python file.")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    if str(source.parent) not in sys.path:  # like `python file.py`: its folder's modules import
        sys.path.insert(0, str(source.parent))
    try:
        spec.loader.exec_module(module)
    except Exception as exc:
        raise UsageError(f"error in scenario file {_where(exc, source, given)}") from exc
    return _Loaded(_attribute(module, attr, given), source, given, True)


def _where(exc: BaseException, source: Path | None, shown: str) -> str:
    """``file:line: Type: message`` plus the source line, for an error raised in ``source``.

    The line is the deepest frame of the traceback in ``source`` (where the file called into
    the code that raised); ``source`` is compared resolved, so relative and absolute paths
    and symbolic links all match.
    """
    if isinstance(exc, SyntaxError) and exc.lineno is not None:
        text = f"\n    {exc.text.strip()}" if exc.text else ""
        file = shown if source is None or _same(exc.filename, source) else exc.filename
        return f"{file}:{exc.lineno}: SyntaxError: {exc.msg}{text}"
    frames = [
        f
        for f in traceback.extract_tb(exc.__traceback__)
        if source is not None and _same(f.filename, source)
    ]
    where = f"{shown}:{frames[-1].lineno}" if frames else shown
    line = f"\n    {frames[-1].line}" if frames and frames[-1].line else ""
    return f"{where}: {type(exc).__name__}: {exc}{_raised_elsewhere(exc, source)}{line}"


def _raised_elsewhere(exc: BaseException, source: Path | None) -> str:
    """`` (raised at helper.py:12)`` when the error came from another file of the user's."""
    frames = traceback.extract_tb(exc.__traceback__)
    if not frames or frames[-1].filename.startswith("<"):
        return ""
    last = Path(frames[-1].filename)
    if (source is not None and _same(str(last), source)) or _library(last):
        return ""
    return f" (raised at {_shown(last)}:{frames[-1].lineno})"


def _library(path: Path) -> bool:
    """True for cbfkit's own files, the standard library and installed packages."""
    import cbfkit.models

    roots = [Path(__file__).parent, *map(Path, cbfkit.models.__path__)]
    roots += [Path(sys.prefix), Path(sys.base_prefix), Path(sys.exec_prefix)]
    resolved = path.resolve()
    return any(resolved.is_relative_to(root.resolve()) for root in roots)


def _same(filename: str | None, source: Path) -> bool:
    if not filename:
        return False
    try:
        return Path(filename).resolve() == source
    except OSError:
        return False


def _attribute(module: Any, attr: str, where: str) -> Scenario:
    if not hasattr(module, attr):
        found = [k for k, v in vars(module).items() if isinstance(v, Scenario)]
        raise UsageError(
            f"{where} has no attribute {attr!r}"
            + (f"; scenarios defined there: {found}" if found else "; define a cbfkit.Scenario")
            + "."
        )
    scen = getattr(module, attr)
    if not isinstance(scen, Scenario):
        raise UsageError(f"{where}:{attr} is a {type(scen).__name__}, not a cbfkit.Scenario.")
    return scen


def _locate(name: str) -> _Loaded:
    target, _, attr = name.partition(":")
    attr = attr or "scenario"
    if target.endswith(".py"):
        return _load_file(target, attr)
    builtin = "." not in target and ":" not in name
    if builtin:
        if target not in BUILTIN:
            raise UsageError(
                f"unknown scenario {name!r}; built-in: {list(BUILTIN)}, or give "
                f"path/to/file.py:NAME or package.module:NAME."
            )
        target = f"cbfkit.models.{target}"
    try:
        module = importlib.import_module(target)
    except ImportError as exc:
        raise UsageError(f"cannot import {target!r}: {exc}") from exc
    except Exception as exc:
        file = getattr(sys.modules.get(target), "__file__", None)
        source = Path(file).resolve() if file else None
        shown = _shown(Path(file)) if file else target
        raise UsageError(f"error in scenario module {_where(exc, source, shown)}") from exc
    file = getattr(module, "__file__", None)
    source = Path(file).resolve() if file else None
    shown = _shown(Path(file)) if file else target
    return _Loaded(_attribute(module, attr, target), source, shown, not builtin)


def load_scenario(name: str) -> Scenario:
    """Find a scenario by built-in name, ``file.py[:ATTR]`` or ``module:ATTR``.

    Raises:
        UsageError: unknown name, missing file, an error inside the file (with file and line).
    """
    return _locate(name).scenario


# --- the output folder ---------------------------------------------------------------------------


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class _Output:
    """The folder a run writes to, checked and claimed before the run, filled atomically.

    Files go to a hidden temporary folder beside the target; :meth:`commit` moves them into
    place (``metrics.json`` last), :meth:`discard` removes them.
    """

    def __init__(self, requested: str | None, name: str, force: bool) -> None:
        self.created = False
        if requested is None:
            self.path = self._claim_default(name)
        else:
            self.path = Path(requested)
            self._check(force)
        try:
            self.tmp = Path(
                tempfile.mkdtemp(prefix=f".{self.path.name}.incomplete-", dir=self.path.parent)
            )
            self.tmp.chmod(0o777 & ~_umask())  # mkdtemp's 0700 would outlive the move
        except OSError as exc:
            self._unclaim()
            raise UsageError(
                f"cannot write next to --out {str(self.path)!r}: {exc.strerror or exc}; "
                "choose a folder you can write to."
            ) from exc

    def _claim_default(self, name: str) -> Path:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        base = f"cbfkit-run-{name}-{stamp}"
        for k in range(1, 10_000):
            path = Path(base if k == 1 else f"{base}-{k}")
            try:
                path.mkdir()  # atomic: a second run in the same second gets the next name
            except FileExistsError:
                continue
            except OSError as exc:
                raise UsageError(
                    f"cannot create the output folder {str(path)!r} here: "
                    f"{exc.strerror or exc}; pass --out DIR."
                ) from exc
            self.created = True
            return path
        raise UsageError(f"every name {base}[-N] is taken; pass --out DIR.")

    def _check(self, force: bool) -> None:
        path = self.path
        if path.exists() and not path.is_dir():
            raise UsageError(f"--out {str(path)!r} is a file, not a folder; give a folder path.")
        if path.is_dir():
            entries = sorted(p.name for p in path.iterdir())
            if entries and not force:
                shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
                count = f"{len(entries)} entr{'y' if len(entries) == 1 else 'ies'}"
                raise UsageError(
                    f"--out {str(path)!r} exists and is not empty ({count}: {shown}); choose a "
                    "new folder, or pass --force to replace cbfkit's files in it."
                )
            if not os.access(path, os.W_OK | os.X_OK):
                raise UsageError(f"--out {str(path)!r} is not writable; choose another folder.")
            return
        try:
            path.mkdir(parents=True)
        except OSError as exc:
            raise UsageError(
                f"cannot create --out {str(path)!r}: {exc.strerror or exc}; choose a folder "
                "you can write to."
            ) from exc
        self.created = True

    def _unclaim(self) -> None:
        if self.created:
            try:
                self.path.rmdir()
            except OSError:
                pass

    def commit(self) -> Path:
        """Move the written files into place; the folder is complete when this returns."""
        if not any(self.path.iterdir()):
            try:
                os.replace(self.tmp, self.path)  # POSIX: atomically replaces an empty folder
                return self.path
            except OSError:
                self.path.rmdir()
                os.replace(self.tmp, self.path)
                return self.path
        # --force into a folder with other files: the old metrics.json goes first, the new
        # one comes last, so the folder never looks complete with a mix of two runs
        (self.path / "metrics.json").unlink(missing_ok=True)
        (self.path / "PARTIAL").unlink(missing_ok=True)
        for item in sorted(self.tmp.iterdir(), key=lambda p: p.name == "metrics.json"):
            target = self.path / item.name
            if target.is_dir() and not item.is_dir():
                shutil.rmtree(target)
            os.replace(item, target)
        self.tmp.rmdir()
        return self.path

    def discard(self) -> None:
        """Remove the temporary files (and the target folder if this run created it empty)."""
        shutil.rmtree(self.tmp, ignore_errors=True)
        self._unclaim()


# --- cbfkit run ----------------------------------------------------------------------------------


_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


def _switch(text: str) -> bool:
    """A yes/no option's value; anything else is refused (never read as false)."""
    if text.lower() in _TRUE + _FALSE:
        return text.lower() in _TRUE
    raise argparse.ArgumentTypeError(
        f"expected no value (on) or one of {'/'.join(_TRUE + _FALSE)}; got {text!r}"
    )


def _flag_type(default: Any) -> Callable[[str], Any]:
    if isinstance(default, bool):
        return _switch
    if isinstance(default, int):
        return int
    if isinstance(default, float):
        return float
    return str


def _scenario_parser(scen: Scenario, prog: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description=scen.description,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        epilog="--traceback (anywhere on the line) prints the full trace of an error. Ctrl-C "
        "keeps the trajectory simulated so far, marked PARTIAL.",
    )
    for opt in scen.options:
        # a yes/no option is a bare flag (--adapt-k2), and still takes a value (--adapt-k2 false)
        switch = isinstance(opt.default, bool)
        bare: dict[str, Any] = {"nargs": "?", "const": True} if switch else {}
        parser.add_argument(
            f"--{opt.name.replace('_', '-')}",
            dest=opt.name,
            type=_flag_type(opt.default),
            default=opt.default,
            choices=opt.choices,
            help=opt.help + (" (a bare flag turns it on; or give true/false)" if switch else ""),
            **bare,
        )
    parser.add_argument(
        "--out",
        default=None,
        help="output folder, new or empty (default: a new folder cbfkit-run-NAME-DATE-TIME)",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="write into a non-empty --out folder, replacing cbfkit's files there",
    )
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument(
        "--save-every",
        type=int,
        default=10,
        help="save every K-th sample of the trajectories (1 keeps all; metrics and figures "
        "always use every sample)",
    )
    return parser


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in (
        "cbfkit",
        "numpy",
        "scipy",
        "sympy",
        "qpsolvers",
        "osqp",
        "clarabel",
        "proxsuite",
        "daqp",
        "matplotlib",
        "xarray",
    ):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            pass
    return out


def _trajectory_ext() -> str:
    try:
        import xarray  # noqa: F401
    except ImportError:
        return ".npz"
    return ".nc"


def _meta(scen: Scenario, options: dict[str, Any], partial: dict[str, Any] | None) -> dict:
    return {
        "scenario": scen.name,
        "options": options,
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "processor": platform.machine()},
        "versions": _versions(),
        "partial": partial is not None,
        **({"interrupted": partial} if partial is not None else {}),
    }


def _write_json(path: Path, data: dict[str, Any]) -> Path:
    path.write_text(json.dumps(jsonable(data), indent=2) + "\n")
    return path


def _write_report(
    scen: Scenario,
    report: Report,
    options: dict[str, Any],
    folder: Path,
    figures: bool,
    every: int,
    done: list[Path],
) -> None:
    """Trajectories, figures, then ``metrics.json`` into ``folder``, appending each to ``done``.

    ``done`` lists the files complete so far, should the writing be interrupted.
    """
    ext = _trajectory_ext()
    for name, traj in report.trajectories.items():
        saved = traj.every(every) if every > 1 else traj
        done.append(save_trajectory(saved, folder / f"trajectory_{name}{ext}", report.signals))
    if figures and report.figures is not None:
        try:
            import matplotlib

            matplotlib.use("Agg")
        except ImportError:
            print(
                "note: matplotlib is not installed, so no figures were drawn; "
                "pip install 'cbfkit[plot]' adds them.",
                file=sys.stderr,
            )
        else:
            for fig in report.figures(folder):
                done.append(Path(fig))
    done.append(_write_json(folder / "metrics.json", _report_meta(scen, report, options, None)))


def _report_meta(
    scen: Scenario, report: Report, options: dict[str, Any], partial: dict[str, Any] | None
) -> dict[str, Any]:
    return {
        **_meta(scen, options, partial),
        "metrics": report.metrics,
        "units": report.units,
        "bounds": bounds_json(report.bounds),
    }


def _save_unfinished(
    scen: Scenario, report: Report, options: dict[str, Any], out: _Output, done: list[Path]
) -> str:
    """Ctrl-C while writing: keep the complete files, mark the folder partial."""
    complete = {p.name for p in done}
    for item in out.tmp.iterdir():  # the file being written when Ctrl-C came is cut short
        if item.name not in complete:
            item.unlink()
    info = {
        "reason": "interrupted (Ctrl-C) while writing the outputs; the run itself completed",
        "written": sorted(complete - {"metrics.json"}),
    }
    (out.tmp / "PARTIAL").write_text(
        f"The outputs of this run of `cbfkit run {scen.name}` were interrupted while being "
        "written: the metrics are complete, the files listed under interrupted.written in "
        "metrics.json are here, the others are missing.\n"
    )
    _write_json(out.tmp / "metrics.json", _report_meta(scen, report, options, info))
    path = out.commit()
    return (
        f"interrupted while writing; the metrics and {len(complete - {'metrics.json'})} "
        f"complete files are saved in {path}/ (marked PARTIAL)"
    )


def _save_partial(
    scen: Scenario, options: dict[str, Any], out: _Output, traj: Any, every: int
) -> str:
    """Save the trajectory a simulation handed over on Ctrl-C; the words for the one line."""
    t_end = float(traj.t[-1]) if traj.t.size else 0.0
    saved = traj.every(every) if every > 1 and traj.u.shape[0] > every else traj
    save_trajectory(saved, out.tmp / f"trajectory_partial{_trajectory_ext()}")
    info = {
        "reason": "interrupted (Ctrl-C) during the simulation",
        "t_reached_s": t_end,
        "duration_s": options.get("duration"),
        "saved": "the trajectory of the run being simulated, up to t_reached_s",
    }
    (out.tmp / "PARTIAL").write_text(
        f"This run of `cbfkit run {scen.name}` was interrupted at t = {t_end:g} s. Only the "
        "trajectory simulated so far is here (trajectory_partial); no metrics, no figures.\n"
    )
    _write_json(out.tmp / "metrics.json", _meta(scen, options, info))
    duration = options.get("duration")
    of = f" of {duration:g} s" if isinstance(duration, (int, float)) else ""
    path = out.commit()
    return (
        f"interrupted at t = {t_end:g} s{of}; the partial trajectory is saved in {path}/ "
        "(marked PARTIAL)"
    )


def _interrupted(exc: KeyboardInterrupt) -> Any:
    """The partial trajectory a simulation attached to Ctrl-C, if any."""
    for err in (exc, exc.__cause__, exc.__context__):
        traj = getattr(err, "trajectory", None)
        if traj is not None:
            return traj
    return None


def _print_warning(message: Any, category: Any, *_: Any, **__: Any) -> None:
    print(f"cbfkit: warning: {message}", file=sys.stderr)


def _run(argv: Sequence[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(
            "usage: cbfkit run NAME [options] [--out DIR] [--force]\n\n"
            f"NAME: a built-in scenario {list(BUILTIN)}, path/to/file.py[:ATTR] or "
            "package.module:ATTR.\n`cbfkit run NAME --help` lists the scenario's options."
        )
        return 0
    loaded = _locate(argv[0])
    scen = loaded.scenario
    parser = _scenario_parser(scen, f"cbfkit run {argv[0]}")
    args = vars(parser.parse_args(list(argv[1:])))
    out_arg, force = args.pop("out"), args.pop("force")
    no_fig, every = args.pop("no_figures"), args.pop("save_every")
    if every < 1:
        raise UsageError(f"--save-every must be >= 1; got {every}.")
    out = _Output(out_arg, scen.name, force)  # checked and claimed before anything runs
    print(f"cbfkit run {scen.name}: {scen.description}")
    print("options: " + ", ".join(f"{k}={v}" for k, v in args.items()))
    print(f"output: {out.path}/ (written when the run ends)", flush=True)
    report: Report | None = None
    done: list[Path] = []
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            warnings.showwarning = _print_warning
            try:
                report = scen(**args)
            except (KeyboardInterrupt, UsageError):
                raise
            except Exception as exc:
                if loaded.user or not isinstance(exc, (CBFKitError, ValueError)):
                    raise _ScenarioFailed(exc, loaded) from exc
                raise
            _write_report(scen, report, args, out.tmp, not no_fig, every, done)
        path = out.commit()
    except KeyboardInterrupt as exc:
        line = "interrupted; nothing written"
        try:
            if report is not None:
                line = _save_unfinished(scen, report, args, out, done)
            elif (traj := _interrupted(exc)) is not None and traj.u.shape[0] > 0:
                line = _save_partial(scen, args, out, traj, every)
        except BaseException:  # a second Ctrl-C, or the partial data could not be written
            line = "interrupted; nothing written"
        if line.endswith("nothing written"):
            out.discard()
        raise _Interrupted(line) from None
    except BaseException:
        out.discard()
        raise
    written = done
    if report.table:
        print()
        print(format_table(report.table))
    print(f"\nwrote {len(written)} files to {path}/:")
    for p in written:
        print(f"  {p.name}")
    return 0


class _Interrupted(Exception):
    """Ctrl-C, with the one line that says what was saved."""


class _ScenarioFailed(Exception):
    """An exception raised while a scenario ran, reported with the scenario's file and line."""

    def __init__(self, exc: BaseException, loaded: _Loaded) -> None:
        where = _where(exc, loaded.source, loaded.shown)
        kind = "scenario file" if loaded.user else "built-in scenario"
        super().__init__(f"the {kind} failed while running: {where}")


# --- the other subcommands and the entry point ----------------------------------------------------


def _list(argv: Sequence[str]) -> int:
    if argv:
        raise UsageError(f"`cbfkit list` takes no arguments; got {list(argv)}.")
    for name in BUILTIN:
        try:
            print(f"{name:10s} {load_scenario(name).description}")
        except UsageError as exc:
            print(f"{name:10s} (unavailable: {exc})")
    return 0


def _solvers(argv: Sequence[str]) -> int:
    if argv:
        raise UsageError(f"`cbfkit solvers` takes no arguments; got {list(argv)}.")
    from .qp import solvers

    print("\n".join(solvers()))
    return 0


def _check(argv: Sequence[str]) -> int:
    from .check_cli import main as check_main

    return check_main(argv)


class Command(NamedTuple):
    """One subcommand: ``handler(argv) -> exit status`` and a line of help."""

    handler: Callable[[Sequence[str]], int]
    help: str


def _sweep(argv: Sequence[str]) -> int:
    from .sweep.cli import main as sweep_main  # dask, zarr: only when asked for

    return sweep_main(argv)


#: Every subcommand, by name (module docstring: adding one is one entry here).
COMMANDS: dict[str, Command] = {
    "run": Command(_run, "run a scenario: `cbfkit run NAME [options]` (NAME --help: options)"),
    "sweep": Command(_sweep, "a scenario over a grid of options and seeds (`cbfkit sweep -h`)"),
    "list": Command(_list, "the built-in scenarios"),
    "solvers": Command(_solvers, "the solvers usable here"),
    "check": Command(_check, "where a scenario's filter has no admissible input (NAME --help)"),
}


def _usage() -> str:
    from . import __version__

    lines = [
        "usage: cbfkit [--version] [--traceback] COMMAND [args]",
        "",
        f"Safety filters from control barrier functions (cbfkit {__version__}).",
        "",
        "commands:",
        *(f"  {name:10s} {cmd.help}" for name, cmd in COMMANDS.items()),
        "",
        "options:",
        "  --version    print the version and exit",
        "  --traceback  on an error, print the full Python traceback too",
    ]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``cbfkit`` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    show_trace = "--traceback" in argv
    argv = [a for a in argv if a != "--traceback"]
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    if argv[0] == "--version":
        from . import __version__

        print(f"cbfkit {__version__}")
        return 0
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        print(
            f"cbfkit: error: unknown command {command!r}; commands: {list(COMMANDS)} "
            "(cbfkit --help)",
            file=sys.stderr,
        )
        return 2
    try:
        return COMMANDS[command].handler(rest)
    except _Interrupted as exc:
        print(f"cbfkit: {exc}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except KeyboardInterrupt:
        print("cbfkit: interrupted; nothing written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # the reader went away (`cbfkit list | head -1`): stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except Exception as exc:
        cause = exc.__cause__ if isinstance(exc, _ScenarioFailed) else exc
        if show_trace and cause is not None:
            traceback.print_exception(type(cause), cause, cause.__traceback__)
        status = 2 if isinstance(exc, UsageError) else 1
        if isinstance(exc, (UsageError, _ScenarioFailed)):
            message = str(exc)
        elif isinstance(exc, (CBFKitError, ValueError)):
            message = f"{type(exc).__name__}: {exc}"  # e.g. a bad option value
        else:
            message = f"{type(exc).__name__}: {exc}{_origin(exc)}"
        # a usage mistake needs no trace; an error raised by code (the user's or cbfkit's) may
        traced = not isinstance(exc, UsageError) or not isinstance(
            exc.__cause__, (type(None), OSError)
        )
        hint = " (--traceback shows the full trace)" if traced and not show_trace else ""
        first, _, more = message.partition("\n")
        print(f"cbfkit: error: {first}{hint}" + (f"\n{more}" if more else ""), file=sys.stderr)
        return status


def _origin(exc: BaseException) -> str:
    """`` (at file:line)`` of the deepest frame of an unexpected error."""
    frames = traceback.extract_tb(exc.__traceback__)
    return f" (at {_shown(Path(frames[-1].filename))}:{frames[-1].lineno})" if frames else ""


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

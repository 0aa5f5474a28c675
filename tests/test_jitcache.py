"""numba's cache of a kernel that calls a kernel of another module (cbfkit._jitcache)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

pytest.importorskip("numba")

_CALLER = """
import numba
from callee import g

@numba.njit(cache=True)
def f():
    return g()
{guard}
"""


def _run(tmp_path) -> str:
    out = subprocess.run(
        [sys.executable, "-c", "import caller; print(caller.f())"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout.strip()


@pytest.mark.parametrize("guarded", [False, True])
def test_a_callee_edit_reaches_the_cached_caller_only_with_the_guard(tmp_path, guarded):
    guard = (
        "import cbfkit._jitcache, callee\ncbfkit._jitcache.guard([f], [__file__, callee.__file__])"
        if guarded
        else ""
    )
    (tmp_path / "caller.py").write_text(_CALLER.format(guard=guard))
    callee = tmp_path / "callee.py"
    callee.write_text(
        textwrap.dedent("import numba\n@numba.njit(cache=True)\ndef g():\n    return 1\n")
    )
    assert _run(tmp_path) == "1"
    callee.write_text(
        textwrap.dedent("import numba\n@numba.njit(cache=True)\ndef g():\n    return 22\n")
    )
    # numba alone keeps the caller's cached code (it checks the caller's file only)
    assert _run(tmp_path) == ("22" if guarded else "1")

"""numba's on-disk cache of the composite kernels, kept in step with the kernels they call.

numba revalidates a cached function against the one source file that defines it. A kernel
that calls kernels of other modules (the one-call filter step calls the tape, the canonical
fill, the dual active-set solver, the certificate and the least-violation link) would go on
running its callees' old code after only their files changed: an upgrade, or an edit in a
checkout. :func:`guard` keeps, beside each composite kernel's cache, a digest of every source
it depends on, and flushes that kernel's cache when the digest changes (numba then compiles it
again at its first call).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

__all__ = ["guard"]


def guard(dispatchers: Iterable[Any], sources: Iterable[str | Path]) -> None:
    """Flush the cache of each numba dispatcher (``cache=True``) unless it was compiled from
    the ``sources`` as they are now.

    Args:
        dispatchers: The composite kernels (numba dispatchers).
        sources: The source files they and their callees are defined in.
    """
    h = hashlib.sha256()
    for src in sorted(str(s) for s in sources):
        h.update(Path(src).read_bytes())
    digest = h.hexdigest()
    for d in dispatchers:
        cache = getattr(d, "_cache", None)  # numba's FunctionCache (absent without cache=True)
        path = getattr(cache, "cache_path", None)
        if cache is None or path is None:
            continue
        f = d.py_func
        stamp = Path(path) / f"{f.__module__}.{f.__qualname__}.cbfkit-sources"
        try:
            if stamp.read_text() == digest:
                continue
        except OSError:
            pass
        cache.flush()
        try:
            stamp.write_text(digest)
        except OSError:  # a read-only cache: numba then keeps nothing on disk either
            pass

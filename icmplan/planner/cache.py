"""An on-disk cache of built solvers, keyed by the structure they were built for.

Building the NLP of a plan (CasADi's symbolic derivatives and IPOPT's setup) costs seconds,
more than a warm-started solve; a second run of the same plan loads the solver instead
(:meth:`casadi.Function.save` / :meth:`casadi.Function.load`) with its index arrays (a plain
``.npz``, no pickle). The key is a hash of everything the build depends on (the icmplan and
CasADi versions, the code of the modules compiled into it, the platform, the sizes, the
obstacles, weights and options): a changed input is a different entry, never a stale one.
Entries are written atomically (a temporary file renamed into place), so concurrent runs at
worst build twice.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

import icmplan
from icmplan.fileio import source_digest

__all__ = ["SolverCache", "as_cache", "default_cache_dir"]


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/icmplan``, else ``~/.cache/icmplan``."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "icmplan"


def as_cache(cache: SolverCache | str | Path | None) -> SolverCache | None:
    """A :class:`SolverCache` from a directory (None: no cache)."""
    if cache is None or isinstance(cache, SolverCache):
        return cache
    return SolverCache(cache)


class SolverCache:
    """Built solvers and their index arrays in ``directory`` (created when first written)."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory).expanduser()
        self.hits = 0
        self.misses = 0

    def __repr__(self) -> str:
        return f"SolverCache({str(self.directory)!r}, hits={self.hits}, misses={self.misses})"

    @staticmethod
    def key(kind: str, structure: Mapping[str, Any]) -> str:
        """Hash of the structure (JSON-serialisable) with the versions it was built by."""
        desc = {
            "kind": kind,
            "icmplan": icmplan.__version__,
            "casadi": ca.CasadiMeta.version(),
            "code": _code_hash(),
            **structure,
        }
        text = json.dumps(desc, sort_keys=True, default=_jsonable)
        return f"{kind}-{hashlib.sha256(text.encode()).hexdigest()[:24]}"

    def load(self, key: str) -> tuple[ca.Function, dict[str, np.ndarray]] | None:
        """The solver and arrays stored under ``key``, or None (missing or unreadable)."""
        fn, arr = self.directory / f"{key}.casadi", self.directory / f"{key}.npz"
        if not (fn.is_file() and arr.is_file()):
            self.misses += 1
            return None
        try:
            with np.load(arr, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
            solver = ca.Function.load(str(fn))
        except (OSError, RuntimeError, ValueError):
            self.misses += 1
            return None
        self.hits += 1
        return solver, arrays

    def store(self, key: str, solver: ca.Function, arrays: Mapping[str, np.ndarray]) -> None:
        """Write ``solver`` and ``arrays`` under ``key``; a cache that cannot be written is
        skipped silently (it only saves time)."""
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            data = dict(arrays)
            savez: Any = np.savez  # numpy's stub types **kwds as allow_pickle
            _atomic(self.directory / f"{key}.npz", lambda p: savez(p, **data), ".npz")
            _atomic(self.directory / f"{key}.casadi", lambda p: solver.save(p), ".casadi")
        except (OSError, RuntimeError):
            pass


@functools.cache
def _code_hash() -> str:
    """Hash of the modules a built solver depends on: an edited formulation under the same
    version number is a new entry too."""
    return source_digest(_BUILT_FROM)


#: Modules whose code is compiled into a cached solver.
_BUILT_FROM = (
    "ocp/spec.py",
    "ocp/layout.py",
    "ocp/build.py",
    "ocp/problem.py",
    "kinematics.py",
    "platform.py",
    "planner/pose_nlp.py",
)


def _atomic(path: Path, write: Any, suffix: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=suffix)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return repr(o)

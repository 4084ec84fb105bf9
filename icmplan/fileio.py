"""Atomic file writing: the one way icmplan writes a file (run files, summaries, tables, figures).

:func:`atomic_write` writes into a temporary file in the target's own folder, flushes and
fsyncs it, and renames it onto the target with :func:`os.replace`, so a reader (or a crash)
sees either the old file or the complete new one, never a part. The temporary file is made
with :func:`tempfile.mkstemp`, which creates it readable by its owner only (0600); it is given
the permissions a plain ``open(path, "w")`` would give a new file (``0o666 & ~umask``) before
the rename, so the result is as readable as any other file the user writes.

:func:`source_digest` hashes icmplan's own sources, for stored results that are only valid for
the code that made them (cached solvers, sweep cells).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from icmplan.errors import InputError, deferred_interrupts

__all__ = [
    "apply_umask",
    "atomic_write",
    "atomic_write_many",
    "atomic_write_text",
    "json_default",
    "probe_folder",
]


def _umask() -> int:
    """The process umask, read without changing it where the system allows (Linux /proc)."""
    try:
        with open("/proc/self/status", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    # Elsewhere the only way to read it is to set it; set it back at once.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _unlink_quietly(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


def probe_folder(folder: str | Path, path: str | Path, what: str = "output") -> None:
    """Raise InputError unless a file can be created in ``folder``; leave nothing behind.

    A probe file is created and removed, which also catches read-only file systems and
    permissions that :func:`os.access` does not see. ``path`` is what the message names
    (``"<path>: cannot write <what> (...)"``): the file or folder the user asked for.
    """
    try:
        fd, probe = tempfile.mkstemp(prefix=".icmplan.", suffix=".probe", dir=folder)
    except OSError as exc:
        raise InputError(f"{path}: cannot write {what} ({exc.strerror})") from None
    os.close(fd)
    _unlink_quietly(probe)


def apply_umask(path: str | Path, directory: bool = False) -> None:
    """Give a file (or folder) we created the mode the user's umask asks for: ``0o666 & ~umask``
    (``0o777 & ~umask`` for a folder), as a plain ``open(path, "w")`` would."""
    os.chmod(path, (0o777 if directory else 0o666) & ~_umask())


def atomic_write(
    path: str | Path, write: Callable[[IO[bytes]], None], what: str = "output"
) -> Path:
    """Write a file atomically: ``write(f)`` fills a temporary file that is renamed onto ``path``.

    Parameters
    ----------
    path : str or Path
        The file to create or replace. Its folder must exist.
    write : callable
        Called once with the temporary file, opened for writing bytes.
    what : str
        What is written, for the error message (``"<path>: cannot write <what> (...)"``).

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    InputError
        If the file cannot be created or written (naming ``path``); an existing ``path`` is then
        left as it was and no temporary file is left behind. Any other exception from ``write``
        propagates, with the same clean-up.
    """
    atomic_write_many([(path, write)], what)
    return Path(path)


def atomic_write_many(
    items: Sequence[tuple[str | Path, Callable[[IO[bytes]], None]]], what: str = "output"
) -> None:
    """Write several files as one: each ``write(f)`` fills a temporary file beside its path, and
    only when all are complete are they renamed onto their paths, with interrupts held back
    over the renames (:func:`icmplan.errors.deferred_interrupts`). A failure (a full disk, say)
    or an interrupt before that leaves every path as it was and no temporary file behind.

    Raises
    ------
    InputError
        Naming the path that could not be written. Any other exception from a ``write``
        propagates, with the same clean-up.
    """
    temps: list[tuple[Path, str]] = []
    try:
        for path, write in items:
            p = Path(path)
            try:
                fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
            except OSError as exc:
                raise InputError(f"{p}: cannot write {what} ({exc.strerror})") from None
            temps.append((p, tmp))
            try:
                with os.fdopen(fd, "wb") as f:
                    os.fchmod(f.fileno(), 0o666 & ~_umask())
                    write(f)
                    f.flush()
                    os.fsync(f.fileno())
            except OSError as exc:
                raise InputError(f"{p}: cannot write {what} ({exc.strerror})") from None
        with deferred_interrupts():
            for p, tmp in temps:
                try:
                    os.replace(tmp, p)
                except OSError as exc:
                    raise InputError(f"{p}: cannot write {what} ({exc.strerror})") from None
    except BaseException:
        for _, tmp in temps:
            _unlink_quietly(tmp)
        raise


def atomic_write_text(path: str | Path, text: str, what: str = "output") -> Path:
    """:func:`atomic_write` of ``text`` encoded as UTF-8."""
    data = text.encode("utf-8")

    def write(f: IO[bytes]) -> None:
        f.write(data)

    return atomic_write(path, write, what)


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for what icmplan writes: numpy arrays and scalars, paths,
    sets (sorted); anything else as its repr."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, set | frozenset):
        return sorted(o)
    return repr(o)


def source_digest(modules: Sequence[str] | None = None) -> str:
    """16 hex digits of SHA-256 over icmplan's Python sources: the ``modules`` given (paths
    relative to the package folder) or every one, each with its path."""
    root = Path(__file__).resolve().parent  # the icmplan package folder
    paths = sorted(root.rglob("*.py")) if modules is None else [root / m for m in modules]
    h = hashlib.sha256()
    for path in paths:
        h.update(path.relative_to(root).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]

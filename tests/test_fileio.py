"""The atomic writer: whole files or none, no temporary left behind, permissions of a plain open."""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import IO

import pytest

from icmplan.errors import InputError
from icmplan.fileio import atomic_write, atomic_write_text, probe_folder


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_new_file_gets_the_permissions_of_open(tmp_path: Path, mask: int) -> None:
    old = os.umask(mask)
    try:
        atomic_write_text(tmp_path / "a.txt", "atomic")
        with open(tmp_path / "b.txt", "w") as f:
            f.write("plain")
    finally:
        os.umask(old)
    assert _mode(tmp_path / "a.txt") == 0o666 & ~mask == _mode(tmp_path / "b.txt")
    assert (tmp_path / "a.txt").read_text() == "atomic"


def test_a_failing_writer_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "run.npz"
    target.write_bytes(b"old")

    def write(f: IO[bytes]) -> None:
        f.write(b"half")
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        atomic_write(target, write)
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.npz"]


def test_an_os_error_while_writing_is_an_input_error_naming_the_file(tmp_path: Path) -> None:
    target = tmp_path / "fig.png"

    def write(f: IO[bytes]) -> None:
        raise OSError(28, "No space left on device")

    with pytest.raises(InputError, match=r"fig\.png: cannot write figure \(No space left"):
        atomic_write(target, write, "figure")
    assert list(tmp_path.iterdir()) == []


def test_a_missing_folder_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"missing/x\.txt: cannot write output"):
        atomic_write_text(tmp_path / "missing" / "x.txt", "x")


def test_replaces_an_existing_file_whole(tmp_path: Path) -> None:
    target = tmp_path / "t.txt"
    target.write_text("a much longer old text")
    assert atomic_write_text(target, "new") == target
    assert target.read_text() == "new"


def test_probe_folder_writes_nothing_and_names_the_path(tmp_path: Path) -> None:
    probe_folder(tmp_path, tmp_path / "out.npz")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match=r"^wanted\.npz: cannot write results \("):
        probe_folder(tmp_path / "missing", "wanted.npz", "results")

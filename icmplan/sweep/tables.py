"""The results table of a sweep: ``results.csv``, ``results.parquet`` and ``results.md``.

One row per cell: its parameters (:data:`~icmplan.sweep.cell.PARAM_COLUMNS`), ``status``
(``ok``/``failed``) and ``error``, every summary metric, the timing columns
(:data:`~icmplan.sweep.cell.TIMING_COLUMNS`) and the run file. The Parquet file is written with
pyarrow (the optional extra ``parquet``; without it the CSV is still written and the message
says what to install). The Markdown file is the README's pivot: one table per platform (and
smoothing and seed, where those vary), scenarios down, controllers across, each cell
``tracking RMS / violations / RMS slip`` and, for the MPC, its fallback share.
"""

from __future__ import annotations

import csv
import io
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

from icmplan.errors import InputError
from icmplan.sweep.cell import PARAM_COLUMNS, TIMING_COLUMNS

__all__ = ["PARQUET_HINT", "columns", "markdown", "write_tables"]

PARQUET_HINT = "pip install 'icmplan[parquet]' (pyarrow) to get results.parquet"

_TAIL = ("run_file",)


def columns(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Column order: parameters, status, error, metrics (in summary order), timing, run file."""
    head = [*PARAM_COLUMNS, "status", "error"]
    fixed = set(head) | set(TIMING_COLUMNS) | set(_TAIL)
    metrics: list[str] = []
    for row in rows:
        for key in row:
            if key not in fixed and key not in metrics:
                metrics.append(key)
    return head + metrics + list(TIMING_COLUMNS) + list(_TAIL)


def _atomic(path: Path, write: Callable[[IO[bytes]], None]) -> Path:
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise InputError(f"{path}: cannot write ({exc.strerror})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _put(f: IO[bytes], data: bytes) -> None:
    f.write(data)


def _csv_text(rows: Sequence[dict[str, Any]], cols: list[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, restval="", extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: ("" if v is None else v) for k, v in row.items()})
    return buf.getvalue()


def write_parquet(rows: Sequence[dict[str, Any]], cols: list[str], path: Path) -> Path | None:
    """Write the table as Parquet with pyarrow; None (and nothing written) without pyarrow."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return None
    data = {}
    for c in cols:
        values = [row.get(c) for row in rows]
        kinds = {type(v) for v in values if v is not None}
        if kinds <= {int, float} and float in kinds:
            values = [None if v is None else float(v) for v in values]
        elif len(kinds) > 1:
            values = [None if v is None else str(v) for v in values]
        data[c] = pa.array(values)
    table = pa.table(data)
    return _atomic(path, lambda f: pq.write_table(table, f))


def _fmt_cell(row: dict[str, Any] | None, mpc: bool) -> str:
    if row is None:
        return "–"
    if row.get("status") != "ok":
        return "failed"
    text = (
        f"{float(row['tracking_rms']):.3f} / {int(row['violations'])} / "
        f"{float(row['slip_rms']):.0e}"
    )
    if mpc:
        text += f" / {100 * float(row['fallback_fraction']):.1f} %"
    return text


def markdown(rows: Sequence[dict[str, Any]], title: str = "") -> str:
    """The pivot tables (scenario × controller) of the rows, README style."""
    if not rows:
        return ""
    varying = [k for k in ("smooth", "seed") if len({str(r.get(k)) for r in rows}) > 1]
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["platform"], *(r.get(k) for k in varying)), []).append(r)
    labels = list(dict.fromkeys(str(r["controller"]) for r in rows))
    mpc = {str(r["controller"]) for r in rows if r.get("controller_name") == "mpc"}
    lines = [f"## {title}", ""] if title else []
    for key, group in groups.items():
        extra = ", ".join(
            f"{k} {'Ruckig' if v is True else 'off' if v is False else v}"
            for k, v in zip(varying, key[1:], strict=True)
        )
        lines.append(
            f"**{key[0]}**{f' ({extra})' if extra else ''} (tracking RMS of ‖t* − t*_cmd‖ in "
            "m/s / limit violations / RMS slip m/s" + (" / MPC fallback" if mpc else "") + ")"
        )
        lines.append("")
        cols = [c for c in labels if any(str(r["controller"]) == c for r in group)]
        lines.append("| scenario | " + " | ".join(cols) + " |")
        lines.append("|---|" + "---|" * len(cols))
        table: dict[str, dict[str, dict[str, Any]]] = {}
        for r in group:
            table.setdefault(str(r["scenario"]), {})[str(r["controller"])] = r
        for scen, by_ctl in table.items():
            cells = [_fmt_cell(by_ctl.get(c), c in mpc) for c in cols]
            lines.append(f"| {scen} | " + " | ".join(cells) + " |")
        lines.append("")
    failed = [r for r in rows if r.get("status") != "ok"]
    if failed:
        lines.append(f"{len(failed)} of {len(rows)} cells failed:")
        lines.append("")
        lines += [f"- `{r['cell_id']}`: {r.get('error', '')}" for r in failed]
        lines.append("")
    return "\n".join(lines)


def write_tables(rows: Sequence[dict[str, Any]], out_dir: Path, title: str = "") -> dict[str, Path]:
    """Write ``results.csv``, ``results.parquet`` (if pyarrow is installed) and ``results.md``."""
    cols = columns(rows)
    files: dict[str, Path] = {}
    text = _csv_text(rows, cols).encode("utf-8")
    files["results.csv"] = _atomic(out_dir / "results.csv", lambda f: _put(f, text))
    pq = write_parquet(rows, cols, out_dir / "results.parquet")
    if pq is not None:
        files["results.parquet"] = pq
    md = markdown(rows, title).encode("utf-8")
    files["results.md"] = _atomic(out_dir / "results.md", lambda f: _put(f, md))
    return files


def read_csv(path: str | Path) -> list[dict[str, str]]:
    """The rows of a ``results.csv`` (values as text)."""
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))

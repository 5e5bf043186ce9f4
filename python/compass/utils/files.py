"""Writes that must not be lost: every file the package writes for a user goes through here, so
that a crash, a kill or a full disk never leaves half a file under the real name."""

from __future__ import annotations

import csv
import json
import os
import re
import secrets
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["atomic_write", "output_file", "output_folder", "safe_name", "write_csv_atomic", "write_json_atomic", "write_text_atomic"]


def atomic_write(path: Path, write: Callable[[Path], Any]) -> None:
    """Calls ``write(tmp)`` for a temporary file beside `path` (same folder, so the rename is
    atomic), then renames it over `path`. The temporary name is unique to the call (process id
    and a random part): two writers of one file each rename a whole file of their own, and the
    last rename wins.

    Raises:
        OSError: The write failed (the temporary file is removed); the message names `path`.
    """
    tmp = path.with_name(f"{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException as e:
        tmp.unlink(missing_ok=True)
        if isinstance(e, OSError):
            raise OSError(e.errno, f"{path}: cannot write: {e.strerror or e}") from e
        raise


def write_text_atomic(path: Path, text: str) -> None:
    atomic_write(path, lambda p: p.write_text(text))


def write_json_atomic(path: Path, value: Any) -> None:
    write_text_atomic(path, json.dumps(value, indent=1) + "\n")


def read_csv_numbers(path: Path) -> list[dict[str, float]]:
    """The rows of a metrics CSV with every value a float, empty cells left out ([] when there
    is no file); a row that repeats the header is skipped.

    Raises:
        ValueError: A cell is not a number; the message names the file, the line and the column.
    """
    if not path.is_file():
        return []
    rows: list[dict[str, float]] = []
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        for r in reader:
            if all(k == v for k, v in r.items() if k is not None):  # a header written again (a restarted writer)
                continue
            try:
                rows.append({k: float(v) for k, v in r.items() if v not in ("", None)})
            except (TypeError, ValueError):
                bad = next(k for k, v in r.items() if not _is_number(v))
                raise ValueError(f"{path}, line {reader.line_num}: {bad} is {r[bad]!r}, not a number (a damaged or "
                                 "mixed-up metrics file: restore it, or start afresh with --resume none)") from None
    return rows


def _is_number(value: object) -> bool:
    try:
        float(value) if value not in ("", None) else 0.0  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return False
    return True


def write_csv_atomic(path: Path, rows: Iterable[dict[str, Any]], fields: Sequence[str]) -> None:
    """A CSV with a header row and `rows` (missing keys left empty)."""

    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(fields), restval="")
            w.writeheader()
            w.writerows(rows)

    atomic_write(path, write)


def output_file(out: Path, name: str, suffixes: tuple[str, ...]) -> Path:
    """The file a result goes to: `out` itself when it names a file of one of `suffixes`
    (``--out steering.onnx``), else ``out/name`` (a folder, made).

    Raises:
        ValueError: `out` is an existing file of another kind.
    """
    if out.suffix.lower() in suffixes and not out.is_dir():
        out.parent.mkdir(parents=True, exist_ok=True)
        return out
    return output_folder(out) / name


def output_folder(out: Path) -> Path:
    """`out` as a folder made for the result (an existing file there is an error, not a target).

    Raises:
        ValueError: `out` is a file.
    """
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: is a file; --out names a folder (its result files go inside)")
    out.mkdir(parents=True, exist_ok=True)
    return out


def safe_name(name: str) -> str:
    """A file name for an id with separators in it (``office/Easy/P000`` -> ``office_Easy_P000``)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "unnamed"

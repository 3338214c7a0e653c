"""Writing files whole or not at all (each writer fills a temporary name beside the target, then renames), and
reading JSON back with errors that name the file."""

from __future__ import annotations

import csv
import io
import json
import math
import struct
from pathlib import Path

import numpy as np

from craternav.nav.csvfile import atomic_file

__all__ = ["atomic_write_bytes", "write_json", "read_json", "read_json_object", "write_npy", "write_csv",
           "to_jsonable"]


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` whole or not at all (``nav.csvfile.atomic_file``), its folder made where
    missing.

    Raises
    ------
    ValueError
        Where ``path`` is a folder.
    OSError
        Naming ``path`` (not the temporary file) where it cannot be written.
    """
    path = Path(path)
    if not path.is_dir():
        path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path, "file", "wb") as fh:
        fh.write(data)
    return path


def to_jsonable(value):
    """Numpy arrays and scalars to lists and floats; NaN and inf to ``None`` (JSON has neither)."""
    if type(value) is float:  # the commonest by far (arrays' elements): first
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def write_json(path: str | Path, obj) -> Path:
    return atomic_write_bytes(path, (json.dumps(to_jsonable(obj), indent=1) + "\n").encode())


def read_json(path: Path):
    """The JSON value in ``path``; a ValueError naming the file where it cannot be read, is not UTF-8 text or is
    not valid JSON (json's own errors name no file)."""
    try:
        return json.loads(path.read_bytes().decode())
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: expected JSON text, got bytes that are not UTF-8 ({exc.reason} at byte "
                         f"{exc.start})") from None
    except (json.JSONDecodeError, RecursionError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    except OSError as exc:  # a folder of that name, or a file that cannot be read
        raise ValueError(f"{path}: cannot read it ({exc.strerror or exc})") from None


def read_json_object(path: Path) -> dict:
    """:func:`read_json` of a file that must hold a JSON object."""
    obj = read_json(path)
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(obj).__name__}")
    return obj


def png_header(path: Path) -> tuple[int, int, int, int]:
    """``(width, height, bit_depth, colour_type)`` from a PNG's header, without decoding it; a ValueError naming the
    file where it holds no PNG (an OSError where it cannot be read)."""
    with open(path, "rb") as fh:
        head = fh.read(26)
    if len(head) < 26 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise ValueError(f"{path}: expected a PNG image")
    return (*struct.unpack(">II", head[16:24]), head[24], head[25])


def write_npy(path: str | Path, array: np.ndarray) -> Path:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return atomic_write_bytes(path, buf.getvalue())


def write_csv(path: str | Path, rows: list, columns: list[str] | None = None) -> Path:
    """Rows as dicts (the ``columns`` among their keys; a missing one is empty) or as sequences in the columns'
    order; None, NaN and inf are written empty."""
    columns = columns or (list(rows[0]) if rows else [])
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        values = [row.get(c) for c in columns] if isinstance(row, dict) else row
        writer.writerow(["" if v is None else v for v in to_jsonable(values)])
    return atomic_write_bytes(path, buf.getvalue().encode())

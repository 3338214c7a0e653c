"""Reading the project's CSV tables (catalogues, detections, labels): one header check and one number
parser for all."""

from __future__ import annotations

import csv
import os

import numpy as np

__all__ = ["read_rows", "numbers"]


def read_rows(path, required) -> list[dict]:
    """The rows of a CSV file as dicts keyed by the stripped header names.

    Raises
    ------
    ValueError
        Naming the file and the required columns that its header lacks.
    """
    path = os.fspath(path)
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        header = [h.strip() for h in (reader.fieldnames or [])]
        missing = [c for c in required if c not in header]
        if missing:
            raise ValueError(f"{path}: expected columns {','.join(required)}, missing {','.join(missing)}")
        reader.fieldnames = header
        return list(reader)


def numbers(path, rows: list[dict], columns, defaults: dict | None = None) -> np.ndarray:
    """The ``columns`` of ``rows`` (from :func:`read_rows`) as floats, (len(rows), len(columns)); a column of
    ``defaults`` may be absent or empty and reads as its default.

    Raises
    ------
    ValueError
        Naming the file, the row (as the file counts lines, header first) and the column of a value that is
        not a number.
    """
    defaults = defaults or {}
    out = np.empty((len(rows), len(columns)))
    for i, row in enumerate(rows):
        for j, col in enumerate(columns):
            raw = row.get(col)
            try:
                out[i, j] = defaults[col] if col in defaults and raw in (None, "") else float(raw)
            except (TypeError, ValueError):
                raise ValueError(f"{os.fspath(path)}: row {i + 2}, column {col}: expected a number, "
                                 f"got {raw!r}") from None
    return out

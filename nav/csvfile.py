"""Reading the project's CSV tables (catalogues, detections, labels): one header check for all."""

from __future__ import annotations

import csv
import os

__all__ = ["read_rows"]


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

"""The project's CSV tables (catalogues, detections, labels): one header check, one number parser and one
atomic writer for all, which nav's other files (the verifier model) use too."""

from __future__ import annotations

import csv
import os
import uuid
from contextlib import contextmanager

import numpy as np

__all__ = ["read_rows", "numbers", "write_rows", "atomic_file"]


def read_rows(path, required) -> list[dict]:
    """The rows of a CSV file as dicts keyed by the stripped header names.

    Raises
    ------
    ValueError
        Naming the file and the required columns that its header lacks.
    """
    path = os.fspath(path)
    try:
        # utf-8-sig: a byte-order mark (as spreadsheets write) is not part of the first column's name.
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            header = [h.strip() for h in (reader.fieldnames or [])]
            missing = [c for c in required if c not in header]
            if missing:
                raise ValueError(f"{path}: expected columns {','.join(required)}, missing {','.join(missing)}")
            twice = sorted({h for h in header if header.count(h) > 1})
            if twice:  # the reader would keep the last one's values without a word
                raise ValueError(f"{path}: expected each column once, got {','.join(twice)} more than once")
            reader.fieldnames = header
            return list(reader)
    except UnicodeDecodeError as exc:  # a ValueError whose message names no file
        raise ValueError(f"{path}: expected CSV text, got bytes that are not UTF-8 ({exc.reason})") from None
    except csv.Error as exc:
        raise ValueError(f"{path}: not a readable CSV file ({exc})") from None


def numbers(path, rows: list[dict], columns, defaults: dict | None = None, *, finite: bool = False,
            positive=()) -> np.ndarray:
    """The ``columns`` of ``rows`` (from :func:`read_rows`) as floats, (len(rows), len(columns)); a column of
    ``defaults`` may be absent or empty and reads as its default. With ``finite``, every value must be finite;
    those of the ``positive`` columns must be finite and > 0.

    Raises
    ------
    ValueError
        Naming the file, the row (as the file counts lines, header first), the column and what was expected of
        a value that is not a number, or not a finite or positive one.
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
    must_be_positive = np.isin(np.asarray(columns, dtype=object), list(positive))
    bad = ((~np.isfinite(out)) & (finite | must_be_positive)) | ((out <= 0) & must_be_positive)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ValueError(f"{os.fspath(path)}: row {i + 2}, column {columns[j]}: expected a finite number"
                         f"{' > 0' if must_be_positive[j] else ''}, got {rows[i].get(columns[j])!r}")
    return out


def write_rows(path, header, rows, what: str) -> None:
    """Write a CSV file of ``header`` and ``rows`` atomically, raising as :func:`atomic_file` does. ``what``
    names the contents in errors."""
    with atomic_file(path, what, newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(header)
        wr.writerows(rows)


@contextmanager
def atomic_file(path, what: str, mode: str = "w", **open_kwargs):
    """A file opened for writing in place of ``path``: a temporary file in the same folder, renamed into place
    when the block ends without an error and removed when it raises, so that a failure leaves no half-written
    file. A symbolic link's target is so replaced; a pipe or a device is written directly. ``what`` names the
    contents in errors.

    Raises
    ------
    ValueError
        Where ``path`` is a folder or its folder does not exist.
    OSError
        Naming ``path`` (not the temporary file) where it cannot be written.
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        raise ValueError(f"path: expected a file name, got the folder {path!r}")
    if os.path.exists(path) and not os.path.isfile(path):
        # A pipe or a device (/dev/stdout) takes the data as it comes: nothing can be renamed onto it.
        try:
            with open(path, mode, **open_kwargs) as fh:
                yield fh
        except OSError as exc:
            raise OSError(f"{path}: cannot write the {what} ({exc.strerror or exc})") from exc
        return
    target = os.path.realpath(path)  # a link's target is written, and the link kept
    folder = os.path.dirname(target)
    if not os.path.isdir(folder):
        raise ValueError(f"path: expected a file in an existing folder, {folder!r} does not exist")
    # A fresh name opened exclusively: the file gets the umask's mode, not mkstemp's 0600.
    tmp = os.path.join(folder, f".{os.path.basename(target)}-{os.getpid()}-{uuid.uuid4().hex}.tmp")
    try:
        with open(tmp, mode.replace("w", "x"), **open_kwargs) as fh:
            yield fh
        os.replace(tmp, target)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise OSError(f"{path}: cannot write the {what} ({exc.strerror or exc})") from exc
        raise

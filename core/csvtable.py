"""Reading the small comma-separated tables users hand the engine.

Reference node displacements, GNSS RTK check points and training manifests
are CSV files with a header row. They share one reader so that every such
file gets the same rules and the same one-line errors, which name the file
and the line.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

from core.errors import InputContentError, InputFileError, MissingFileError


@dataclass(frozen=True)
class CsvTable:
    """A CSV file's header and rows.

    Attributes
    ----------
    header_line : int
        Line number of the header row.
    header : list of str
        Column names, stripped and lower case.
    rows : list of (int, list of str)
        Line number and fields of each data row; blank rows are skipped.
    """

    header_line: int
    header: list[str]
    rows: list[tuple[int, list[str]]]


def read_csv_table(path: str | Path, what: str) -> CsvTable:
    """Read a CSV file with a header row whose every row has the header's field count.

    Parameters
    ----------
    path : path
    what : str
        What the file is, for messages ("reference CSV", "manifest").

    Raises
    ------
    MissingFileError
        The file does not exist.
    InputFileError
        It cannot be read.
    InputContentError
        It is not UTF-8 text or not valid CSV, is empty, or a row's field
        count differs from the header's.
    """
    path = Path(path)
    if not path.exists():
        raise MissingFileError(f"{path}: {what} does not exist")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputContentError(f"{path}: {what} is not UTF-8 text ({exc})") from None
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read {what} ({exc})") from None
    reader = csv.reader(io.StringIO(text))
    rows = []
    try:
        for fields in reader:
            if any(f.strip() for f in fields):
                rows.append((reader.line_num, fields))
    except csv.Error as exc:
        raise InputContentError(f"{path}: line {reader.line_num}: {what} is not valid CSV "
                             f"({exc})") from None
    if not rows:
        raise InputContentError(f"{path}: {what} is empty; expected a header row")
    header = [h.strip().lower() for h in rows[0][1]]
    for line, fields in rows[1:]:
        if len(fields) != len(header):
            raise InputContentError(f"{path}: line {line}: {len(fields)} fields in {what}, the "
                                 f"header has {len(header)}")
    return CsvTable(rows[0][0], header, rows[1:])

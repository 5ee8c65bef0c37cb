"""Reading the project's small CSV files with one error style (file named, exact header)."""
from __future__ import annotations

import csv
from pathlib import Path


def read_csv_rows(path: Path, header: tuple[str, ...] | None, error: type[Exception],
                  label: str = '') -> list[list[str]]:
    """All rows of a CSV file, header row first.

    Args:
        path: The file.
        header: The exact header the file must start with (cells stripped), or None.
        error: Exception class raised, with a message naming the file.
        label: Prefix of the message (e.g. ``'route '``).

    Raises:
        error: The file cannot be read, or its header is not ``header``.
    """
    try:
        with path.open(newline='', encoding='utf-8') as handle:
            rows = list(csv.reader(handle))
    except OSError as err:
        raise error(f'{label}{path}: cannot read ({err.strerror})') from err
    if header is not None and (not rows or tuple(c.strip() for c in rows[0]) != header):
        raise error(f'{label}{path}: header must be {",".join(header)}')
    return rows

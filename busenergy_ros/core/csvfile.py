"""Reading the project's small CSV files with one error style (file named, exact header)."""
from __future__ import annotations

import csv
from pathlib import Path

from busenergy_ros.core.constants import CSV_BOUNDS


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
    except UnicodeDecodeError as err:
        raise error(f'{label}{path}: not a UTF-8 text file (byte {err.start}: '
                    f'{err.object[err.start:err.start + 1]!r})') from err
    except csv.Error as err:
        raise error(f'{label}{path}: not a CSV text file ({err})') from err
    if header is not None and (not rows or tuple(c.strip() for c in rows[0]) != header):
        raise error(f'{label}{path}: header must be {",".join(header)}')
    return rows


def check_bounds(value: float, column: str, where: str, error: type[Exception]) -> float:
    """Refuse a value outside the physical bounds of its column (:data:`CSV_BOUNDS`).

    Args:
        value: The value (already a finite float).
        column: The CSV column name (a key of :data:`CSV_BOUNDS`; others are not checked).
        where: Start of the message, naming the file and line.
        error: Exception class raised.

    Raises:
        error: The value is outside the bounds, with both named.
    """
    bounds = CSV_BOUNDS.get(column)
    if bounds is not None and not bounds[0] <= value <= bounds[1]:
        raise error(f'{where}: {column} {value:g} is outside the physical range '
                    f'[{bounds[0]:g}, {bounds[1]:g}]')
    return value

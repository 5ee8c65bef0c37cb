"""What every command-line tool shares: error handling, exit codes, atomic outputs.

Contract (CONTRACT section 4): exit 0 on success, 2 on bad usage or input with ONE stderr line
naming what is wrong (no traceback), and never a half-written output: files are written to a
temporary sibling and renamed into place; output directories are filled in a temporary sibling
directory and renamed at the end.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

EXIT_OK = 0
EXIT_BAD_INPUT = 2


class ToolError(Exception):
    """Bad usage or input: reported as one line on stderr, exit code 2."""


def strip_ros_args(argv: Sequence[str]) -> list[str]:
    """Drop a ``--ros-args ... [--]`` block (as ``ros2 run`` may append one)."""
    out: list[str] = []
    inside = False
    for arg in argv:
        if arg == '--ros-args':
            inside = True
            continue
        if inside and arg == '--':
            inside = False
            continue
        if not inside:
            out.append(arg)
    return out


class _Parser(argparse.ArgumentParser):
    """argparse that raises :class:`ToolError` (one line) instead of printing usage and exiting."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise ToolError(f'{self.prog}: {message}')


def make_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """An argument parser whose usage errors become :class:`ToolError`."""
    return _Parser(prog=prog, description=description)


def run_tool(prog: str, body: Callable[[list[str]], int], argv: Sequence[str] | None) -> int:
    """Run ``body(args)``; turn known input errors into one stderr line and exit code 2.

    Known input errors: :class:`ToolError`, the core's ``ParamError``/``RouteError``/
    ``LossMapError`` (all ``ValueError``), ``bagio.BagError`` and ``OSError`` on files.
    """
    from busenergy_ros.core.params import ParamError
    from busenergy_ros.core.powertrain import LossMapError
    from busenergy_ros.core.route import RouteError
    known: tuple[type[BaseException], ...] = (ToolError, ParamError, LossMapError, RouteError)
    with contextlib.suppress(ImportError):
        from busenergy_ros.bagio import BagError
        known = known + (BagError,)
    args = strip_ros_args(sys.argv[1:] if argv is None else argv)
    try:
        return body(args)
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    except known as err:
        message = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        if not message.startswith(prog):
            message = f'{prog}: {message}'
        print(message, file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as err:
        print(f'{prog}: {err.filename or ""}: {err.strerror or err}'.replace(': :', ':'),
              file=sys.stderr)
        return EXIT_BAD_INPUT


def read_numeric_csv(path: Path, required: Sequence[str], optional: Sequence[str] = (),
                     header_hint: str = 'must contain') -> dict[str, Any]:
    """Read a CSV of numbers by column name; every value must be a finite number.

    Returns ``{column: float64 array}`` for the ``required`` columns and those ``optional``
    ones the header has.

    Raises:
        ToolError: naming the file, and the line and column of the first bad value.
    """
    import numpy as np

    from busenergy_ros.core.csvfile import read_csv_rows
    rows = read_csv_rows(path, None, ToolError)
    if not rows:
        raise ToolError(f'{path}: empty file')
    header = [c.strip() for c in rows[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise ToolError(f'{path}: missing column {missing[0]!r} (header {header_hint} '
                        f'{",".join(required)})')
    cols = list(required) + [c for c in optional if c in header]
    index = [header.index(c) for c in cols]
    data: list[list[float]] = []
    for line_no, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        values = []
        for col, i in zip(cols, index):
            text = row[i].strip() if i < len(row) else ''
            try:
                value = float(text)
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                raise ToolError(f'{path}: line {line_no}: column {col} is {text!r} '
                                '(NaN or not a number)')
            values.append(value)
        data.append(values)
    if not data:
        raise ToolError(f'{path}: no data rows')
    arr = np.asarray(data, dtype=np.float64)
    return {c: arr[:, k] for k, c in enumerate(cols)}


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _tmp_sibling(path: Path, suffix: str = '') -> Path:
    fd, name = tempfile.mkstemp(prefix=f'.{path.name}.', suffix=suffix + '.tmp', dir=path.parent)
    os.close(fd)
    os.chmod(name, 0o666 & ~_umask())  # mkstemp makes 0600; outputs get the usual mode
    return Path(name)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` through a temporary sibling and an atomic rename."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_sibling(target)
    try:
        tmp.write_text(text, encoding='utf-8')
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_json(path: str | os.PathLike[str], data: Any) -> None:
    """Write ``data`` as indented JSON, atomically; NaN/inf are refused (not valid JSON)."""
    atomic_write_text(path, json.dumps(data, indent=2, allow_nan=False) + '\n')


@contextlib.contextmanager
def atomic_output_file(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary sibling path to write; renamed onto ``path`` on success only."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_sibling(target, suffix=target.suffix)
    try:
        yield tmp
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def atomic_output_dir(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a fresh temporary sibling directory; on success it replaces ``path`` whole.

    Files already in ``path`` that the tool does not write again are kept (they are copied
    into the new directory first), so re-running a tool into the same folder is safe.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f'.{target.name}.', suffix='.tmp', dir=target.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    try:
        if target.is_dir():
            shutil.copytree(target, tmp, dirs_exist_ok=True)
        elif target.exists():
            raise ToolError(f'{target}: exists and is not a directory')
        yield tmp
        backup = None
        if target.exists():
            backup = target.with_name(f'.{target.name}.old')
            if backup.exists():
                shutil.rmtree(backup)
            os.replace(target, backup)
        os.replace(tmp, target)
        if backup is not None:
            shutil.rmtree(backup, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def use_agg_backend() -> Any:
    """Import matplotlib with the non-interactive Agg backend (only when a plot is asked for)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt

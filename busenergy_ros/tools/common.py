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
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from busenergy_ros import tempfiles
from busenergy_ros.node.rosargs import strip_ros_args as strip_ros_args  # re-exported



EXIT_OK = 0
EXIT_BAD_INPUT = 2


class ToolError(Exception):
    """Bad usage or input: reported as one line on stderr, exit code 2."""


class _Parser(argparse.ArgumentParser):
    """argparse that raises :class:`ToolError` (one line) instead of printing usage and exiting."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise ToolError(f'{self.prog}: {message}')


def make_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """An argument parser whose usage errors become :class:`ToolError`."""
    return _Parser(prog=prog, description=description)


def known_input_errors() -> tuple[type[BaseException], ...]:
    """The exception types that are bad input, not program bugs (see :func:`run_tool`)."""
    from busenergy_ros.core.params import ParamError
    from busenergy_ros.core.powertrain import LossMapError
    from busenergy_ros.core.route import RouteError
    known: tuple[type[BaseException], ...] = (ToolError, ParamError, LossMapError, RouteError)
    with contextlib.suppress(ImportError):
        from busenergy_ros.bagio import BagError
        known = known + (BagError,)
    return known


def error_line(prog: str, err: BaseException) -> str:
    """The one line a tool prints for a known input error or an ``OSError``."""
    if isinstance(err, OSError) and not isinstance(err, known_input_errors()):
        return f'{prog}: {err.filename or ""}: {err.strerror or err}'.replace(': :', ':')
    message = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    return message if message.startswith(prog) else f'{prog}: {message}'


def run_tool(prog: str, body: Callable[[list[str]], int], argv: Sequence[str] | None) -> int:
    """Run ``body(args)``; turn known input errors into one stderr line and exit code 2.

    Known input errors: :class:`ToolError`, the core's ``ParamError``/``RouteError``/
    ``LossMapError`` (all ``ValueError``), ``bagio.BagError`` and ``OSError`` on files.
    """
    known = known_input_errors()
    args = strip_ros_args(sys.argv[1:] if argv is None else argv)
    try:
        return body(args)
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    except known + (OSError,) as err:
        print(error_line(prog, err), file=sys.stderr)
        return EXIT_BAD_INPUT


def load_diagnose_trip(path: str) -> Any:
    """A trip bag that ``diagnose`` can use (``bagio.TripData``): with measured dc_power.

    Raises:
        ToolError: the bag has no ``/powertrain/dc_power`` messages.
        BagError: the bag cannot be read.
    """
    from busenergy_ros import bagio
    trip = bagio.read_trip(path, min_velocity_messages=2)
    if not trip.has_power or len(trip.power_t_s) == 0:
        raise ToolError(f'{path}: no /powertrain/dc_power messages: nothing to diagnose')
    return trip


def read_numeric_csv(path: Path, required: Sequence[str], optional: Sequence[str] = (),
                     header_hint: str = 'must contain') -> dict[str, Any]:
    """Read a CSV of numbers by column name; every value must be a finite number.

    Returns ``{column: float64 array}`` for the ``required`` columns and those ``optional``
    ones the header has.

    Raises:
        ToolError: naming the file, and the line and column of the first bad value.
    """
    import numpy as np

    from busenergy_ros.core.csvfile import check_bounds, read_csv_rows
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
        for col, i in zip(cols, index, strict=True):
            text = row[i].strip() if i < len(row) else ''
            try:
                value = float(text)
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                raise ToolError(f'{path}: line {line_no}: column {col} is {text!r} '
                                '(NaN or not a number)')
            check_bounds(value, col, f'{path}: line {line_no}', ToolError)
            values.append(value)
        data.append(values)
    if not data:
        raise ToolError(f'{path}: no data rows')
    arr = np.asarray(data, dtype=np.float64)
    return {c: arr[:, k] for k, c in enumerate(cols)}


def _tmp_sibling(path: Path) -> Path:
    tempfiles.remove_stale(path.parent, path.name)
    tmp = path.parent / tempfiles.temp_name(path.name)
    tmp.touch(mode=0o666, exist_ok=False)
    return tmp


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` through a temporary sibling and an atomic rename.

    Prefer :class:`Outputs`, which also checks that nothing the tool did not write is
    replaced and that all outputs of a run appear together.
    """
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
    atomic_write_text(path, json_text(data, Path(path)))


@contextlib.contextmanager
def atomic_output_file(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary sibling path to write; renamed onto ``path`` on success only."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_sibling(target)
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
    tempfiles.remove_stale(target.parent, target.name)
    tmp = target.parent / tempfiles.temp_name(target.name)
    tmp.mkdir(mode=0o777)
    try:
        if target.is_dir():
            shutil.copytree(target, tmp, dirs_exist_ok=True)
        elif target.exists():
            raise ToolError(f'{target}: exists and is not a directory')
        yield tmp
        tempfiles.commit_renames([tempfiles.Rename(
            tmp, target, backup=target.parent / tempfiles.temp_name(target.name))])
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


# --------------------------------------------------------------------------------------------
# The output rules of every tool
# --------------------------------------------------------------------------------------------

#: rosbag2 ``custom_data`` key that marks a bag written by one of the tools (value: the tool).
WRITTEN_BY_KEY = 'busenergy_ros.written_by'

#: Folders above an output's folder searched for stale temporaries of it (those a killed run
#: made when the output's folder did not exist yet).
STALE_SEARCH_LEVELS = 3

#: Kinds of output :meth:`Outputs.file` knows, and how an existing file of that kind is
#: recognised (only such a file may be replaced).
FILE_KINDS = ('json', 'png', 'yaml', 'csv', 'text', 'html', 'parquet')


def json_text(data: Any, where: Path | str = 'report') -> str:
    """``data`` as indented JSON; a non-finite number is a :class:`ToolError` naming its key."""
    def walk(node: Any, key: str) -> None:
        if isinstance(node, float) and not math.isfinite(node):
            raise ToolError(f'{where}: {key or "value"} is {node!r}, not a finite number '
                            '(an input value outside its physical range?)')
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f'{key}.{k}' if key else str(k))
        elif isinstance(node, (list, tuple)):
            for i, v in enumerate(node):
                walk(v, f'{key}[{i}]')
    walk(data, '')
    return json.dumps(data, indent=2, allow_nan=False) + '\n'


def _head(path: Path, size: int = 4096) -> bytes:
    with path.open('rb') as handle:
        return handle.read(size)


def _is_kind(path: Path, kind: str, header: Sequence[str] | None,
             signature: str | None) -> bool:
    """True if the existing regular file ``path`` is an output of this kind."""
    try:
        if path.stat().st_size == 0:
            return True
        head = _head(path)
        if signature is not None:
            return head.startswith(signature.encode('utf-8'))
        if kind == 'png':
            return head.startswith(b'\x89PNG\r\n\x1a\n')
        if kind == 'parquet':
            return head.startswith(b'PAR1')
        if kind == 'html':
            return head.lstrip().lower().startswith((b'<!doctype html', b'<html'))
        text = path.read_text(encoding='utf-8')
        if kind == 'json':
            return isinstance(json.loads(text), (dict, list))
        if kind == 'yaml':
            import yaml
            doc = yaml.safe_load(text)
            return isinstance(doc, dict) and any(
                isinstance(v, dict) and 'ros__parameters' in v for v in doc.values())
        if kind == 'csv':
            first = text.splitlines()[0] if text else ''
            return header is not None and [c.strip() for c in first.split(',')] == list(header)
    except (OSError, ValueError):
        return False
    return False


def _is_our_bag(path: Path) -> bool:
    """True for an empty directory or a rosbag2 directory a tool of this package wrote."""
    try:
        if not any(path.iterdir()):
            return True
        import yaml
        meta = yaml.safe_load((path / 'metadata.yaml').read_text(encoding='utf-8'))
        custom = meta['rosbag2_bagfile_information'].get('custom_data') or {}
        return bool(custom.get(WRITTEN_BY_KEY))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False


def _real(path: Path) -> Path:
    return Path(os.path.realpath(os.path.abspath(path)))


def _inside(inner: Path, outer: Path) -> bool:
    return inner != outer and outer in inner.parents


@dataclass
class _Output:
    target: Path
    real: Path
    kind: str
    temp: Path
    is_dir: bool


class Outputs:
    """All outputs of one run: checked first, produced under hidden names, renamed together.

    The rules (the same for every tool; CONTRACT section 4 "never leaves a half-written
    output"):

    - an output never replaces data the tool did not write: an existing file is replaced
      only if it is of the output's kind (a JSON document for a report, a PNG for a plot, a
      parameters YAML, a CSV with the same header, ...), an existing directory for a bag only
      if it is empty or a bag written by one of these tools (``custom_data``
      :data:`WRITTEN_BY_KEY`); anything else is refused with one line naming the path;
    - an output may not be an input of the run, lie inside an input directory or contain an
      input, and no two outputs may be the same path or one inside the other;
    - every output is produced under a hidden temporary name next to it (in its nearest
      existing folder), and only when the whole run succeeded are they all renamed into
      place (missing folders are made then). On an error none appears, and no folder is made;
    - all outputs of a run appear together, or none do, even when the run is killed while
      renaming: before the first rename a commit journal listing every (temporary, target)
      pair and the run's process id is written (atomically, fsynced) into every folder
      concerned (:func:`busenergy_ros.tempfiles.commit_renames`). A later run of any tool
      that writes into one of those folders first rolls forward a journal whose process is
      gone (every temporary was complete before the first rename), then cleans up. The roll
      forward replaces only what the killed run was replacing: a target that someone changed
      since is kept, and a bag's old directory is removed only once the new one is in place;
    - error messages name the user's path, never a temporary one;
    - temporaries left by killed runs (their process is gone) are removed when a later run
      writes the same output.

    Use as a context manager: outputs are committed when the block ends normally and
    discarded when it raises::

        with Outputs(PROG, inputs=[args.bag, args.params]) as out:
            report_tmp = out.file(args.report, 'json')   # declare every output first
            plot_tmp = out.file(args.plot, 'png') if args.plot else None
            ... long computation, write into the temporary paths ...
            out.write_json(args.report, report)           # or write the path yourself
    """

    def __init__(self, prog: str, inputs: Iterable[str | os.PathLike[str] | None] = ()
                 ) -> None:
        self.prog = prog
        self._inputs: list[Path] = []
        self._outputs: list[_Output] = []
        self._done = False
        self.add_inputs(*inputs)

    # ---- declaring -----------------------------------------------------------------------
    def add_inputs(self, *paths: str | os.PathLike[str] | None) -> None:
        """Declare more inputs (None is skipped); outputs may not touch them."""
        for path in paths:
            if path is None or str(path) == '':
                continue
            real = _real(Path(path))
            self._inputs.append(real)
            for out in self._outputs:
                self._check_input_collision(out.target, out.real, [real])

    def _check_input_collision(self, target: Path, real: Path, inputs: Sequence[Path]) -> None:
        for inp in inputs:
            if real == inp:
                raise ToolError(f'{target}: is an input of this run; not overwriting it')
            if _inside(real, inp):
                raise ToolError(f'{target}: lies inside the input {inp}; not writing there')
            if _inside(inp, real):
                raise ToolError(f'{target}: contains the input {inp}; not replacing it')

    def _declare(self, path: str | os.PathLike[str], kind: str, is_dir: bool,
                 header: Sequence[str] | None = None, signature: str | None = None) -> _Output:
        if self._done:
            raise RuntimeError('Outputs: already committed or discarded')
        target = Path(path)
        if str(path) == '' or target.name in ('', '.', '..'):
            raise ToolError(f'{path!r}: not a usable output path')
        real = _real(target)
        self._check_input_collision(target, real, self._inputs)
        for other in self._outputs:
            if other.real == real:
                raise ToolError(f'{target}: given for two outputs of this run')
            if (other.is_dir and _inside(real, other.real)) or (
                    is_dir and _inside(other.real, real)):
                raise ToolError(f'{target}: overlaps the output {other.target}')
        if real.exists() or real.is_symlink():
            if is_dir:
                if not real.is_dir():
                    raise ToolError(f'{target}: exists and is not a directory; not replacing '
                                    'it')
                if not _is_our_bag(real):
                    raise ToolError(f'{target}: exists and is not a bag written by this tool; '
                                    'not replacing it (remove it or choose another path)')
            else:
                if real.is_dir():
                    raise ToolError(f'{target}: is a directory')
                if not real.is_file() or not _is_kind(real, kind, header, signature):
                    raise ToolError(f'{target}: exists and is not a {kind} file this tool '
                                    'wrote; not replacing it (remove it or choose another path)')
        folder = real.parent
        while not folder.exists():
            folder = folder.parent
        if not folder.is_dir():
            raise ToolError(f'{target}: {folder} is not a directory')
        if not os.access(folder, os.W_OK | os.X_OK):
            raise ToolError(f'{target}: cannot write in {folder} (permission denied)')
        # A killed run made its temporary in the nearest folder that existed then, which may
        # lie above today's (the run that followed made the folders): look there too.
        for level, stale_dir in enumerate((real.parent, *real.parent.parents)):
            if level > STALE_SEARCH_LEVELS:
                break
            tempfiles.remove_stale(stale_dir, real.name)
        temp = folder / tempfiles.temp_name(real.name)
        try:
            if is_dir:
                temp.mkdir(mode=0o777)
            else:
                temp.touch(mode=0o666, exist_ok=False)
        except OSError as err:
            raise ToolError(f'{target}: cannot write ({err.strerror})') from err
        out = _Output(target, real, kind, temp, is_dir)
        self._outputs.append(out)
        return out

    def file(self, path: str | os.PathLike[str], kind: str, *,
             header: Sequence[str] | None = None, signature: str | None = None) -> Path:
        """Declare an output file; returns the temporary path to write it to.

        Args:
            path: The user's output path.
            kind: One of :data:`FILE_KINDS`; decides which existing file may be replaced.
            header: For ``csv``: the header row an existing file must have to be replaced.
            signature: The text the tool's own file of this kind starts with (``text`` kind;
                overrides the kind's check for any kind).

        Raises:
            ToolError: The output breaks one of the rules (see the class).
        """
        if kind not in FILE_KINDS:
            raise ValueError(f'unknown output kind {kind!r}')
        return self._declare(path, kind, False, header, signature).temp

    def bag(self, path: str | os.PathLike[str]) -> Path:
        """Declare an output rosbag2 directory; returns the (not yet existing) path to write.

        Write the bag with ``custom_data`` :data:`WRITTEN_BY_KEY` set (so a later run may
        replace it).
        """
        return self._declare(path, 'bag', True).temp / 'bag'

    def temp(self, path: str | os.PathLike[str]) -> Path:
        """The temporary path of a declared output."""
        real = _real(Path(path))
        for out in self._outputs:
            if out.real == real:
                return out.temp / 'bag' if out.is_dir else out.temp
        raise KeyError(str(path))

    def write_text(self, path: str | os.PathLike[str], text: str) -> None:
        """Write ``text`` to a declared output (into its temporary)."""
        self.temp(path).write_text(text, encoding='utf-8')

    def write_json(self, path: str | os.PathLike[str], data: Any) -> None:
        """Write ``data`` as JSON to a declared output; non-finite numbers are refused."""
        self.write_text(path, json_text(data, Path(path)))

    # ---- finishing -----------------------------------------------------------------------
    def commit(self) -> None:
        """Rename every output into place (all were complete before the first rename)."""
        if self._done:
            return
        self._done = True
        try:
            for out in self._outputs:
                src = out.temp / 'bag' if out.is_dir else out.temp
                if not src.exists():
                    raise ToolError(f'{out.target}: was not produced')
            renames = [tempfiles.Rename(out.temp / 'bag', out.real, out.temp,
                                        out.real.parent / tempfiles.temp_name(out.real.name))
                       if out.is_dir else tempfiles.Rename(out.temp, out.real)
                       for out in self._outputs]
            tempfiles.commit_renames(renames)
        except OSError as err:
            where = next((o.target for o in self._outputs
                          if err.filename is not None and os.fspath(err.filename) in (
                              str(o.real), str(o.temp), str(o.temp / 'bag'))),
                         self._outputs[-1].target if self._outputs else '')
            raise ToolError(f'{where}: cannot write ({err.strerror})') from err
        finally:
            self._remove_temps()

    def discard(self) -> None:
        """Remove every temporary; nothing appears."""
        self._done = True
        self._remove_temps()

    def _remove_temps(self) -> None:
        for out in self._outputs:
            with contextlib.suppress(OSError):
                if out.temp.is_dir():
                    shutil.rmtree(out.temp)
                elif out.temp.exists():
                    out.temp.unlink()

    def user_path(self, name: str | os.PathLike[str] | None) -> str | None:
        """The user's path for a temporary (or a path inside one); None if not ours."""
        if name is None:
            return None
        text = os.fspath(name)
        for out in self._outputs:
            temp = str(out.temp)
            if text == temp or text.startswith(temp + os.sep):
                return str(out.target)
        return None

    def __enter__(self) -> Outputs:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: Any) -> None:
        if exc is None:
            self.commit()
            return
        self.discard()
        if isinstance(exc, OSError):
            user = self.user_path(exc.filename)
            if user is not None:
                raise ToolError(f'{user}: cannot write ({exc.strerror or exc})') from exc


def merged_params(base_path: Path, updates: dict[str, Any], out_dir: Path, note: str) -> str:
    """A complete parameters YAML: ``base_path`` with ``updates`` and its file paths re-based.

    Relative file parameters of the base file are rewritten relative to ``out_dir`` (absolute
    when there is no common root), so that the new file, written into ``out_dir``, loads as it
    is. Values in ``updates`` are taken as given (e.g. a file name inside ``out_dir``).
    """
    from busenergy_ros.core.params import PARAMS, load_params_file, params_to_yaml
    base = load_params_file(base_path)
    values = dict(base.values)
    for spec in PARAMS:
        if spec.ptype == 'string' and spec.name.endswith('_file') and values[spec.name]:
            resolved = base.resolve(spec.name)
            assert resolved is not None
            try:
                values[spec.name] = os.path.relpath(resolved.resolve(), out_dir.resolve())
            except ValueError:
                values[spec.name] = str(resolved.resolve())
    values.update(updates)
    return params_to_yaml(values, comments=note)


def use_agg_backend() -> Any:
    """Import matplotlib with the non-interactive Agg backend (only when a plot is asked for)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt

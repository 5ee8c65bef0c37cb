"""Hidden temporary siblings of outputs: one naming scheme, and the removal of stale ones.

Every output of the tools (and every bag ``bagio`` writes) is produced under a hidden name
``.<target name>.busenergy-<pid>-<random>.tmp<suffix>`` next to its target (``<suffix>`` is
the target's, e.g. ``.png``, for writers that choose the format by the suffix) and renamed
into place when complete. A run killed with SIGKILL cannot remove its temporaries; the next
run that writes the same target removes those whose process is gone (:func:`remove_stale`),
so they never pile up.
Temporaries of a process that is still running are left alone.

Several renames that must appear together (all outputs of a run, or a directory replacing an
older one through a backup) go through :func:`commit_renames`, which writes a commit journal
first. A run killed between two renames leaves the journal; :func:`remove_stale` (so any
later run that writes into one of the folders concerned) rolls such a journal of a dead
process forward before it removes anything: the set is completed, never torn.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

TAG = 'busenergy'
_PATTERN = re.compile(rf'^\.(?P<name>.+)\.{TAG}-(?P<pid>\d+)-[0-9a-f]+\.tmp(\.[^.]*)?$')


def temp_name(target_name: str) -> str:
    """A fresh hidden temporary name for an output called ``target_name``."""
    suffix = os.path.splitext(target_name)[1]
    return f'.{target_name}.{TAG}-{os.getpid()}-{os.urandom(4).hex()}.tmp{suffix}'


def owner_pid(name: str) -> tuple[str, int] | None:
    """``(target name, pid)`` of a temporary made by :func:`temp_name`, else None."""
    match = _PATTERN.match(name)
    if match is None:
        return None
    return match.group('name'), int(match.group('pid'))


def pid_alive(pid: int) -> bool:
    """True if a process with this id exists (another user's counts as alive)."""
    if pid <= 0:
        return False
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale(folder: Path, target_name: str | None = None) -> list[Path]:
    """Remove the temporaries in ``folder`` left by processes that no longer exist.

    First every commit journal of a dead process in ``folder`` is rolled forward
    (:func:`recover`), whatever ``target_name`` is: a temporary that a journal still needs
    is never removed.

    Args:
        folder: Directory to scan (nothing happens if it does not exist).
        target_name: Only temporaries of this output name; None: all of them.

    Returns:
        The paths removed.
    """
    removed: list[Path] = []
    needed = recover(folder)
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        owner = owner_pid(entry.name)
        if owner is None or owner[0] == JOURNAL or (
                needed and os.path.realpath(entry.path) in needed):
            continue
        if target_name is not None and owner[0] not in (target_name, JOURNAL_PART):
            continue
        if pid_alive(owner[1]):
            continue
        path = Path(entry.path)
        try:
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(path)
            else:
                path.unlink()
        except FileNotFoundError:
            continue
        except OSError:
            continue
        removed.append(path)
    return removed


# --------------------------------------------------------------------------------------------
# Renames that appear together: the commit journal
# --------------------------------------------------------------------------------------------

#: Target name of commit journals (``.busenergy-commit.journal.busenergy-<pid>-<hex>.tmp...``);
#: a journal being written is first a temporary of :data:`JOURNAL_PART`.
JOURNAL = 'busenergy-commit.journal'
JOURNAL_PART = 'busenergy-commit.part'
_JOURNAL_VERSION = 1


@dataclass(frozen=True)
class Rename:
    """One rename of a set: the complete temporary ``src`` becomes ``dst``.

    Attributes:
        src: The complete file or directory to rename (it may lie inside ``temp``).
        dst: Its target.
        temp: The hidden temporary that holds ``src`` (removed after the rename); None:
            ``src`` itself.
        backup: For a directory target: where an existing ``dst`` is moved first (it is
            removed after ``src`` took its place); None for files (``os.replace``).
    """

    src: Path
    dst: Path
    temp: Path | None = None
    backup: Path | None = None


def _abs(path: Path) -> Path:
    return Path(os.path.abspath(path))


def _identity(path: Path) -> list[int] | None:
    """What a target is now (None: it does not exist): to see whether someone changed it."""
    try:
        st = path.lstat()
    except FileNotFoundError:
        return None
    if path.is_dir() and not path.is_symlink():
        return [st.st_dev, st.st_ino]
    return [st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns]


def _fsync(path: Path, directory: bool = False) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _fsync_tree(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        for root, _, files in os.walk(path):
            for name in files:
                _fsync(Path(root) / name)
            _fsync(Path(root), directory=True)
    else:
        _fsync(path)


def _remove(path: Path | None) -> None:
    if path is None:
        return
    with contextlib.suppress(OSError):
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


def _apply(entry: dict[str, Any]) -> None:
    """Do one rename of a journal (again): idempotent, and never over a changed target.

    A target that is no longer what it was when the commit began (someone else wrote it in
    between) is left as it is; the temporary is then dropped.
    """
    src, dst = Path(entry['src']), Path(entry['dst'])
    backup = Path(entry['backup']) if entry.get('backup') else None
    if os.path.lexists(src):
        now = _identity(dst)
        if now is not None and now != entry['dst_id']:
            return
        dst.parent.mkdir(parents=True, exist_ok=True)
        try:
            if backup is not None and now is not None:
                os.rename(dst, backup)
            os.replace(src, dst)
        except FileNotFoundError:  # another process recovering the same journal did it
            pass
    elif backup is not None and not os.path.lexists(dst) and os.path.lexists(backup):
        # Renamed, then the new target was removed: put the old one back rather than lose it.
        with contextlib.suppress(OSError):
            os.rename(backup, dst)
    _remove(backup)


def _finish(entries: Sequence[dict[str, Any]], journals: Sequence[str]) -> None:
    for entry in entries:
        _remove(Path(entry['temp']) if entry.get('temp') else None)
    for journal in journals:
        with contextlib.suppress(OSError):
            os.unlink(journal)


def commit_renames(renames: Sequence[Rename], *, sync: bool = True) -> None:
    """Rename every ``src`` onto its ``dst`` so that, seen after any kill, all or none did.

    With more than one rename (a directory with a backup counts two), a commit journal
    listing every rename and this process's id is written first (complete temporary,
    fsync, atomic rename) into every folder concerned: each temporary's, each target's and
    each backup's. Then the renames are done and the journals removed. A run killed in
    between leaves a journal whose owner is dead; :func:`remove_stale` in any of those
    folders rolls it forward (every ``src`` was complete before the first rename, so
    completing the set is correct).

    Args:
        renames: The renames, done in this order; each ``src`` must be complete.
        sync: fsync the sources and the journal first (survives a power cut too).

    Raises:
        OSError: A rename failed (the renames before it are done; the journal is removed).
    """
    renames = [Rename(_abs(r.src), _abs(r.dst), r.temp and _abs(r.temp),
                      r.backup and _abs(r.backup)) for r in renames]
    entries: list[dict[str, Any]] = []
    for ren in renames:
        ren.dst.parent.mkdir(parents=True, exist_ok=True)
        backup = ren.backup if ren.backup is not None and os.path.lexists(ren.dst) else None
        entries.append({'src': str(ren.src), 'dst': str(ren.dst),
                        'temp': str(ren.temp) if ren.temp is not None else None,
                        'backup': str(backup) if backup is not None else None,
                        'dst_id': _identity(ren.dst)})
    steps = sum(2 if e['backup'] else 1 for e in entries)
    if steps <= 1:
        for entry in entries:
            _apply(entry)
        _finish(entries, [])
        return
    if sync:
        for ren in renames:
            _fsync_tree(ren.src)
    folders: list[Path] = []
    for ren in renames:
        for folder in (ren.temp or ren.src).parent, ren.dst.parent, (
                ren.backup.parent if ren.backup is not None else None):
            if folder is not None and folder not in folders:
                folders.append(folder)
    name = temp_name(JOURNAL)
    journals = [str(folder / name) for folder in folders]
    text = json.dumps({'version': _JOURNAL_VERSION, 'pid': os.getpid(), 'renames': entries,
                       'journals': journals}, indent=1)
    for folder, journal in zip(folders, journals, strict=True):
        part = folder / temp_name(JOURNAL_PART)
        try:
            with part.open('x', encoding='utf-8') as handle:
                handle.write(text)
                handle.flush()
                if sync:
                    os.fsync(handle.fileno())
            os.replace(part, journal)
        finally:
            _remove(part if part.exists() else None)
        if sync:
            _fsync(folder, directory=True)
    try:
        for entry in entries:
            _apply(entry)
    finally:
        _finish(entries, journals)


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """Serialise recoveries of journals in ``folder`` between processes."""
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        yield
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def recover(folder: Path) -> set[str]:
    """Roll forward every commit journal in ``folder`` whose process is gone.

    Returns:
        The paths (as strings) of temporaries that a journal still needs because its
        recovery failed (e.g. permission denied); :func:`remove_stale` keeps them.
    """
    needed: set[str] = set()
    try:
        names = [e.name for e in os.scandir(folder)]
    except OSError:
        return needed
    for name in names:
        owner = owner_pid(name)
        if owner is None or owner[0] != JOURNAL or pid_alive(owner[1]):
            continue
        path = os.path.join(folder, name)
        try:
            doc = json.loads(Path(path).read_text(encoding='utf-8'))
            entries, journals = doc['renames'], [str(j) for j in doc['journals']]
            protects = [os.path.realpath(e['temp'] or e['src']) for e in entries]
        except FileNotFoundError:
            continue  # recovered meanwhile by another process
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            # Unreadable (commit_renames renames a journal into place complete): nothing to
            # roll forward; keep it and every temporary beside it.
            needed.update(os.path.realpath(os.path.join(folder, n)) for n in names)
            continue
        # Every recovery of one set takes the same lock (the folder of its first journal).
        with _locked(Path(journals[0]).parent if journals else Path(folder)):
            if not os.path.lexists(path):
                continue  # recovered meanwhile by another process
            try:
                for entry in entries:
                    _apply(entry)
                _finish(entries, [*journals, path])
            except OSError:
                needed.update(protects)
    return needed

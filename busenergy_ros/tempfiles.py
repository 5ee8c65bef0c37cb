"""Hidden temporary siblings of outputs: one naming scheme, and the removal of stale ones.

Every output of the tools (and every bag ``bagio`` writes) is produced under a hidden name
``.<target name>.busenergy-<pid>-<random>.tmp<suffix>`` next to its target (``<suffix>`` is
the target's, e.g. ``.png``, for writers that choose the format by the suffix) and renamed
into place when complete. A run killed with SIGKILL cannot remove its temporaries; the next
run that writes the same target removes those whose process is gone (:func:`remove_stale`),
so they never pile up.
Temporaries of a process that is still running are left alone.
"""
from __future__ import annotations

import os
import re
import secrets
import shutil
from pathlib import Path

TAG = 'busenergy'
_PATTERN = re.compile(rf'^\.(?P<name>.+)\.{TAG}-(?P<pid>\d+)-[0-9a-f]+\.tmp(\.[^.]*)?$')


def temp_name(target_name: str) -> str:
    """A fresh hidden temporary name for an output called ``target_name``."""
    suffix = os.path.splitext(target_name)[1]
    return f'.{target_name}.{TAG}-{os.getpid()}-{secrets.token_hex(4)}.tmp{suffix}'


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

    Args:
        folder: Directory to scan (nothing happens if it does not exist).
        target_name: Only temporaries of this output name; None: all of them.

    Returns:
        The paths removed.
    """
    removed: list[Path] = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        owner = owner_pid(entry.name)
        if owner is None or (target_name is not None and owner[0] != target_name):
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

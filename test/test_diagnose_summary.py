"""``diagnose --summary`` stages nothing outside the outputs: its figures are outputs too.

The three figures (``<stem>_residual.png``, ``<stem>_energy.png``, ``<stem>_parameter.png``) are
declared with the summary and drawn straight into their hidden temporaries next to it, so a run
killed while drawing leaves only :mod:`busenergy_ros.tempfiles` temporaries of a dead process
(which the next run removes) and nothing in the system's temporary folder. SYNTHETIC trip.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path
from typing import Any

import matplotlib.figure
import pytest
from test_kill import T0, small_params, small_trip

from busenergy_ros import bagio, tempfiles
from busenergy_ros.tools import diagnose

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ('s_residual.png', 's_energy.png', 's_parameter.png')


@pytest.fixture
def inputs(tmp_path: Path) -> list[str]:
    ins = tmp_path / 'in'
    ins.mkdir()
    bagio.write_trip_bag(ins / 'trip', small_trip(800), t0_ns=T0)
    return [str(ins / 'trip'), '--params', str(small_params(ins))]


def argv(inputs: list[str], root: Path) -> list[str]:
    return [*inputs, '--report', str(root / 'out' / 'd.json'), '--summary',
            str(root / 'out' / 'sum' / 's.md'), '--quiet']


def test_figures_are_drawn_into_temporaries_next_to_the_summary(
        inputs: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    system_tmp = tmp_path / 'system_tmp'
    system_tmp.mkdir()
    monkeypatch.setattr(tempfile, 'tempdir', str(system_tmp))
    drawn: list[Path] = []
    real_savefig = matplotlib.figure.Figure.savefig

    def savefig(self: Any, fname: Any, *args: Any, **kwargs: Any) -> None:
        drawn.append(Path(fname))
        real_savefig(self, fname, *args, **kwargs)
    monkeypatch.setattr(matplotlib.figure.Figure, 'savefig', savefig)
    assert diagnose.main(argv(inputs, tmp_path)) == 0
    # Each figure went into a temporary of its own output, in the nearest existing folder
    # of the summary (out/sum/ does not exist before the run).
    assert len(drawn) == len(FIGURES)
    assert {tempfiles.owner_pid(p.name) for p in drawn} == {(n, os.getpid()) for n in FIGURES}
    assert {p.parent for p in drawn} == {tmp_path}
    for name in FIGURES:
        assert (tmp_path / 'out' / 'sum' / name).read_bytes().startswith(b'\x89PNG')
    assert '(s_residual.png)' in (tmp_path / 'out' / 'sum' / 's.md').read_text()
    assert list(system_tmp.iterdir()) == []
    assert [p for p in tmp_path.rglob('*') if '.tmp' in p.name] == []


KILLED_WHILE_DRAWING = textwrap.dedent('''
    import os, sys
    import matplotlib.figure
    from busenergy_ros.tools import diagnose
    real, drawn = matplotlib.figure.Figure.savefig, []
    def savefig(self, fname, *args, **kwargs):
        if len(drawn) == 2:
            os._exit(9)  # SIGKILL-like: no clean-up of any kind
        drawn.append(fname)
        real(self, fname, *args, **kwargs)
    matplotlib.figure.Figure.savefig = savefig
    sys.exit(diagnose.main(sys.argv[1:]))
''')


def test_a_run_killed_while_drawing_leaves_nothing_the_next_run_keeps(
        inputs: list[str], tmp_path: Path) -> None:
    system_tmp = tmp_path / 'system_tmp'
    system_tmp.mkdir()
    env = {**os.environ, 'TMPDIR': str(system_tmp), 'MPLCONFIGDIR': str(tmp_path / 'mpl')}
    proc = subprocess.run([sys.executable, '-c', KILLED_WHILE_DRAWING, *argv(inputs, tmp_path)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
                          check=False)
    assert proc.returncode == 9, proc.stderr
    assert list(system_tmp.iterdir()) == [], 'staged in the system temporary folder'
    left = [p for p in tmp_path.iterdir() if p.name.startswith('.')]
    assert left and all(tempfiles.owner_pid(p.name) is not None for p in left), left
    assert not (tmp_path / 'out').exists()  # nothing appeared
    assert diagnose.main(argv(inputs, tmp_path)) == 0
    assert [p for p in tmp_path.rglob('*') if '.tmp' in p.name] == []
    for name in FIGURES:
        assert (tmp_path / 'out' / 'sum' / name).read_bytes().startswith(b'\x89PNG')

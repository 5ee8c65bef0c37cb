"""All outputs of a run appear together, or none do, even when the run is killed mid-commit.

:class:`busenergy_ros.tools.common.Outputs` renames a run's complete temporaries into place
through :func:`busenergy_ros.tempfiles.commit_renames`, which writes a commit journal first. Here
a child process commits a set of four outputs (a report, a plot, a parameters file in a folder
that does not exist yet and a bag replacing an older one through a backup: five renames) over
the outputs of an earlier run, and dies with ``os._exit`` after ``k`` of the renames (or after
all of them, before the journal is removed). Whatever ``k``, the next run of a tool that writes
into one of the folders concerned must find every output of the killed run in place, the old
bag gone and no temporary or journal left.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from busenergy_ros import tempfiles
from busenergy_ros.tools.common import WRITTEN_BY_KEY, Outputs

ROOT = Path(__file__).resolve().parents[1]
RENAMES = 5  # three files, and a bag: old -> backup, new -> target

CHILD = textwrap.dedent('''
    import os, sys
    from pathlib import Path
    from busenergy_ros import tempfiles
    from busenergy_ros.tools import common

    root, kill_at = Path(sys.argv[1]), sys.argv[2]
    calls = 0

    def counted(real):
        def wrapper(src, dst, *args, **kwargs):
            global calls
            if tempfiles.JOURNAL_PART not in os.fspath(src):  # the journal's own placement
                if str(calls) == kill_at:
                    os._exit(9)
                calls += 1
            return real(src, dst, *args, **kwargs)
        return wrapper

    os.replace = counted(os.replace)
    os.rename = counted(os.rename)
    if kill_at == 'finish':
        tempfiles._finish = lambda *a: os._exit(9)
    with common.Outputs('t') as out:
        out.file(root / 'out' / 'r.json', 'json')
        out.write_text(root / 'out' / 'r.json', '{"run": "new"}')
        out.file(root / 'out' / 'r.png', 'png').write_bytes(b'\\x89PNG\\r\\n\\x1a\\nnew')
        out.file(root / 'out' / 'learned' / 'params.yaml', 'yaml').write_text(
            'n:\\n  ros__parameters: {run: new}\\n')
        bag = out.bag(root / 'bags' / 'pred')
        bag.mkdir()
        (bag / 'metadata.yaml').write_text(sys.argv[3])
        (bag / 'data.mcap').write_text('new')
    sys.exit(3)  # not reached when killed
''')


def bag_metadata(run: str) -> str:
    return ('rosbag2_bagfile_information:\n  custom_data:\n'
            f'    {WRITTEN_BY_KEY}: {run}\n')


def earlier_run(root: Path) -> None:
    """The outputs of a complete earlier run (the learned/ folder was not asked for then)."""
    (root / 'out').mkdir()
    (root / 'out' / 'r.json').write_text('{"run": "old"}')
    (root / 'out' / 'r.png').write_bytes(b'\x89PNG\r\n\x1a\nold')
    (root / 'bags' / 'pred').mkdir(parents=True)
    (root / 'bags' / 'pred' / 'metadata.yaml').write_text(bag_metadata('old'))
    (root / 'bags' / 'pred' / 'data.mcap').write_text('old')


def runs_seen(root: Path) -> dict[str, str | None]:
    """Which run each output is from ('old', 'new' or None: missing)."""
    def text(path: Path) -> str | None:
        return path.read_text(errors='replace') if path.exists() else None
    report = text(root / 'out' / 'r.json')
    plot = text(root / 'out' / 'r.png')
    params = text(root / 'out' / 'learned' / 'params.yaml')
    bag = text(root / 'bags' / 'pred' / 'data.mcap')
    return {'r.json': report and json.loads(report)['run'],
            'r.png': plot and plot[-3:],
            'params.yaml': params and ('new' if 'new' in params else 'old'),
            'pred': bag}


def hidden(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob('.*'))


def journals(root: Path) -> list[Path]:
    return [p for p in root.rglob('.*')
            if (tempfiles.owner_pid(p.name) or ('', 0))[0] == tempfiles.JOURNAL]


def kill_during_commit(root: Path, kill_at: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, '-c', CHILD, str(root), kill_at, bag_metadata('new')],
                          cwd=ROOT, capture_output=True, text=True, timeout=60, check=False)


@pytest.mark.parametrize('touch', ['out', 'bags'])
@pytest.mark.parametrize('kill_at', [*map(str, range(RENAMES)), 'finish'])
def test_kill_after_k_of_n_renames_is_rolled_forward_by_the_next_run(
        tmp_path: Path, kill_at: str, touch: str) -> None:
    earlier_run(tmp_path)
    proc = kill_during_commit(tmp_path, kill_at)
    assert proc.returncode == 9, proc.stderr
    seen = runs_seen(tmp_path)
    k = RENAMES if kill_at == 'finish' else int(kill_at)
    # The kill really tore the set: k renames done (the bag counts two), the journal left.
    done = [seen['r.json'] == 'new', seen['r.png'] == 'new', seen['params.yaml'] == 'new',
            seen['pred'] == 'new']
    assert sum(done) == min(k, 3) + (k == RENAMES), seen
    if k == 4:
        assert seen['pred'] is None  # the old bag is in its backup, the new one not yet moved
    assert journals(tmp_path), hidden(tmp_path)
    # Any later run that writes into one of the folders concerned completes the set first.
    with Outputs('next') as out:
        out.file(tmp_path / touch / 'other.txt', 'text').write_text('x')
    assert runs_seen(tmp_path) == dict.fromkeys(seen, 'new')
    assert (tmp_path / 'bags' / 'pred' / 'metadata.yaml').read_text() == bag_metadata('new')
    assert hidden(tmp_path) == [], 'temporaries or journals left'


def test_a_complete_commit_leaves_no_journal(tmp_path: Path) -> None:
    earlier_run(tmp_path)
    proc = kill_during_commit(tmp_path, 'never')
    assert proc.returncode == 3, proc.stderr
    assert runs_seen(tmp_path) == dict.fromkeys(runs_seen(tmp_path), 'new')
    assert hidden(tmp_path) == []


def torn_set(root: Path, monkeypatch: pytest.MonkeyPatch, after: int) -> list[Path]:
    """Commit a, b, c in this process, 'killed' after ``after`` renames; journals kept."""
    targets = [root / n for n in ('a.txt', 'b.txt', 'c.txt')]
    renames = []
    for target in targets:
        target.write_text('old')
        temp = root / tempfiles.temp_name(target.name)
        temp.write_text('new')
        renames.append(tempfiles.Rename(temp, target))
    real_replace, calls = os.replace, []

    def replace(src: str, dst: str) -> None:
        if tempfiles.JOURNAL_PART not in os.fspath(src):
            if len(calls) == after:
                raise KeyboardInterrupt  # stands in for the kill
            calls.append(src)
        real_replace(src, dst)
    monkeypatch.setattr(os, 'replace', replace)
    monkeypatch.setattr(tempfiles, '_finish', lambda *a: None)  # a killed run cleans nothing
    with pytest.raises(KeyboardInterrupt):
        tempfiles.commit_renames(renames)
    monkeypatch.undo()
    return targets


def test_a_journal_of_a_running_process_is_left_alone(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    targets = torn_set(tmp_path, monkeypatch, 1)
    before = hidden(tmp_path)
    assert len(before) == 3  # the journal and the two temporaries not yet renamed
    assert tempfiles.remove_stale(tmp_path) == []  # its owner (this process) is alive
    assert hidden(tmp_path) == before
    assert [t.read_text() for t in targets] == ['new', 'old', 'old']
    monkeypatch.setattr(tempfiles, 'pid_alive', lambda pid: False)
    tempfiles.remove_stale(tmp_path, 'c.txt')
    assert [t.read_text() for t in targets] == ['new', 'new', 'new']
    assert hidden(tmp_path) == []


def test_a_target_changed_since_the_kill_is_kept(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    targets = torn_set(tmp_path, monkeypatch, 1)
    targets[2].write_text('written by the user after the kill')
    monkeypatch.setattr(tempfiles, 'pid_alive', lambda pid: False)
    tempfiles.remove_stale(tmp_path)
    assert [t.read_text() for t in targets] == ['new', 'new',
                                                'written by the user after the kill']
    assert hidden(tmp_path) == []


def test_an_unreadable_journal_protects_every_temporary_beside_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    targets = torn_set(tmp_path, monkeypatch, 1)
    for journal in journals(tmp_path):
        journal.write_text('{ not json')
    before = hidden(tmp_path)
    monkeypatch.setattr(tempfiles, 'pid_alive', lambda pid: False)
    tempfiles.remove_stale(tmp_path)
    assert hidden(tmp_path) == before  # nothing it might still need is deleted
    assert [t.read_text() for t in targets] == ['new', 'old', 'old']


def test_bagio_replacing_a_bag_is_journaled(tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    import numpy as np

    from busenergy_ros import bagio
    bag = tmp_path / 'trip'
    bagio.write_float64_topics(bag, 0, {'/x': (np.arange(3.0), np.zeros(3))})
    real_replace, journal_seen = os.replace, []

    def replace(src: str, dst: str) -> None:
        journal_seen.append(bool(journals(tmp_path)))
        real_replace(src, dst)
    monkeypatch.setattr(os, 'replace', replace)
    bagio.write_float64_topics(bag, 0, {'/x': (np.arange(4.0), np.ones(4))}, overwrite=True)
    monkeypatch.undo()
    assert journal_seen[-1], 'the rename of the new bag happened without a journal'
    assert len(bagio.read_float64_topics(bag, ('/x',))['/x'][0]) == 4
    assert hidden(tmp_path) == []

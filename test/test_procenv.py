"""Process settings of the tools and the node (``busenergy_ros.procenv``), in fresh processes.

Each case starts its own interpreter (the settings act once, at import, before numpy loads), with
the thread and malloc variables removed from the environment unless the case sets them.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from busenergy_ros.procenv import MALLOC_ENV, THREAD_ENV

ROOT = Path(__file__).resolve().parents[1]

#: Imports ``first``, then numpy; prints the thread variables, the process's thread count after
#: numpy is loaded, and what tune_process reports (None if nothing imported it).
PROBE = '''
import importlib, json, os, sys
first = sys.argv[1]
if first:
    importlib.import_module(first)
import numpy
threads = int([line.split()[1] for line in open('/proc/self/status')
               if line.startswith('Threads:')][0])
procenv = sys.modules.get('busenergy_ros.procenv')
print(json.dumps({'env': {k: os.environ.get(k) for k in NAMES}, 'threads': threads,
                  'malloc': procenv.tune_process() if procenv else None}))
'''.replace('NAMES', repr(THREAD_ENV))

linux_glibc = pytest.mark.skipif(
    not sys.platform.startswith('linux')
    or not (os.confstr('CS_GNU_LIBC_VERSION') or '').startswith('glibc'),
    reason='thread count from /proc and mallopt need Linux with glibc')


def probe(first: str, **env_set: str) -> dict[str, Any]:
    """Run :data:`PROBE` in a fresh interpreter with a cleaned environment plus ``env_set``."""
    env = {k: v for k, v in os.environ.items() if k not in THREAD_ENV and k not in MALLOC_ENV}
    env.update(env_set)
    res = subprocess.run([sys.executable, '-c', PROBE, first], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=120, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


@linux_glibc
@pytest.mark.parametrize('package', ['busenergy_ros.tools', 'busenergy_ros.node'])
def test_tools_and_node_run_numpy_with_one_thread_and_keep_malloc_memory(package: str) -> None:
    seen = probe(package)
    assert seen['env'] == dict.fromkeys(THREAD_ENV, '1')
    assert seen['threads'] == 1, seen  # OpenBLAS started no pool
    assert seen['malloc'] == dict.fromkeys(MALLOC_ENV, True)  # both mallopt calls succeeded


@linux_glibc
def test_the_library_alone_changes_nothing() -> None:
    seen = probe('busenergy_ros.core.replay')
    assert seen['env'] == dict.fromkeys(THREAD_ENV)
    assert seen['malloc'] is None
    if (os.cpu_count() or 1) > 1:  # what the tools avoid: a BLAS thread per core
        assert seen['threads'] > 1, seen


@linux_glibc
def test_the_users_settings_win() -> None:
    seen = probe('busenergy_ros.tools', OPENBLAS_NUM_THREADS='2', OMP_NUM_THREADS='3',
                 MALLOC_TRIM_THRESHOLD_='65536')
    assert seen['env'] == {'OPENBLAS_NUM_THREADS': '2', 'OMP_NUM_THREADS': '3',
                           'MKL_NUM_THREADS': '1'}
    if (os.cpu_count() or 1) > 1:
        assert seen['threads'] == 2, seen
    # glibc took the user's trim threshold at start; only the mmap threshold is ours.
    assert seen['malloc'] == {'MALLOC_TRIM_THRESHOLD_': False, 'MALLOC_MMAP_THRESHOLD_': True}


def test_a_tool_freezes_the_start_up_objects_once() -> None:
    """freeze_startup_objects: the objects of the imports leave the collector, only once."""
    code = ('import gc, json\n'
            'from busenergy_ros.procenv import freeze_startup_objects\n'
            'before = gc.get_freeze_count()\n'
            'first = freeze_startup_objects()\n'
            'frozen = gc.get_freeze_count()\n'
            'garbage = [[] for _ in range(1000)]\n'
            'second = freeze_startup_objects()\n'
            'print(json.dumps([before, first, frozen, second, gc.get_freeze_count()]))\n')
    res = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True, text=True,
                         timeout=120, check=True)
    before, first, frozen, second, after = json.loads(res.stdout.strip().splitlines()[-1])
    assert before == 0 and first is True and frozen > 1000
    assert second is False and after == frozen  # later objects stay collectable

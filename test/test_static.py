"""Static checks: ruff (pyflakes + pycodestyle, 99 columns) everywhere, mypy --strict on the
whole package (its configuration, for the unannotated rclpy and dask, is in setup.cfg)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def test_ruff_clean() -> None:
    result = subprocess.run([sys.executable, '-m', 'ruff', 'check', '--no-cache', '--select',
                             'E,F,W', '--line-length', '99', 'busenergy_ros', 'test', 'bench',
                             'launch', 'setup.py'], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_mypy_strict_on_the_package() -> None:
    result = subprocess.run([sys.executable, '-m', 'mypy', '--strict', '--ignore-missing-imports',
                             '--no-incremental', '--cache-dir', '/dev/null',
                             'busenergy_ros'], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr

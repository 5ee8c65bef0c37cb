"""A one-line progress bar on stderr for the command-line tools (no ROS, no numpy)."""
from __future__ import annotations

import sys


class ProgressBar:
    """A one-line progress bar on stderr, only when stderr is a terminal."""

    def __init__(self, label: str, enabled: bool | None = None) -> None:
        self.label = label
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self._last = -1

    def __call__(self, fraction: float) -> None:
        if not self.enabled:
            return
        pct = int(100 * min(max(fraction, 0.0), 1.0))
        if pct == self._last:
            return
        self._last = pct
        bar = '#' * (pct // 4)
        sys.stderr.write(f'\r{self.label:<8} [{bar:<25}] {pct:3d}%')
        if pct >= 100:
            sys.stderr.write('\n')
        sys.stderr.flush()

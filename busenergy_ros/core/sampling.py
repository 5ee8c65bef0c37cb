"""Does the speed filter fit the rate the velocity really arrives at?

The estimator's windows are counted in samples (``estimator.filter_window_samples``,
``estimator.derivative_window_samples``) and its gap rule in seconds (``estimator.max_gap_s``).
The defaults were chosen at 10 Hz, where the filter's 27 samples span 2.6 s: long enough to
average the speed noise, short enough to follow the jerk corners (README, power fidelity). A
logger at another rate changes the span and with it the physics of the filter, silently: at
2 Hz the same 27 samples span 13 s and smear every acceleration phase (on the SYNTHETIC city
trips −3.7 / −6.1 % of discharged / regenerated energy against the declared model on the
plant's true motion), at 50 Hz they span 0.52 s and the power RMSE is 3.5 times that of the
suggested window (19.0 against 5.4 kW); at 1 Hz most intervals exceed ``max_gap_s`` = 1 s and
count as gaps (``bench/bench_rates.py``).

This module states the time spans the defaults stand for (:data:`DESIGN_FILTER_SPAN_S`,
:data:`DESIGN_DERIVATIVE_SPAN_S`, :data:`GAP_INTERVALS`) and, from a median sample interval,
what the settings span and which values would give the design spans at that rate
(:func:`window_fit`). ``replay`` reports it (``sampling`` block, a note when it does not fit)
and the node publishes the same check in its diagnostics (``inputs``), so the user is told
which parameter to change to what. Nothing is changed automatically: the node and ``replay``
must use the same filter, and the node cannot know the rate before the samples arrive.
"""
from __future__ import annotations

from dataclasses import dataclass

#: Time span of the speed filter's window that the default (27 samples at 10 Hz) stands for [s].
DESIGN_FILTER_SPAN_S = 2.6
#: Time span of diagnose's centred derivative line (11 samples at 10 Hz) [s].
DESIGN_DERIVATIVE_SPAN_S = 1.0
#: The filter's span counts as fitting the rate within these factors of the design span
#: (1.17-3.51 s). Below: the power RMSE grows as the window shortens (at 0.52 s, 50 Hz with
#: 27 samples, 3.5x the 2.6 s window's); above: the energy bias grows (4 s, N=41 at 10 Hz,
#: 2.5-2.9x the 2.6 s window's; README, power fidelity and other logger rates).
SPAN_TOLERANCE = (0.45, 1.35)
#: ``max_gap_s`` should hold this many median sample intervals (jitter and a dropped sample
#: must not make a gap).
GAP_INTERVALS = 2.5
#: ``max_gap_s`` below this many median intervals: most intervals are gaps.
MIN_GAP_INTERVALS = 1.5
#: Fewest positive intervals for a median worth a check.
MIN_INTERVALS = 20
#: Largest window a suggestion names: the upper bound of ``estimator.filter_window_samples`` and
#: ``estimator.derivative_window_samples`` in :mod:`busenergy_ros.core.params` (at 10 Hz 20 s;
#: above 77 Hz the 2.6 s filter span is not reachable and the suggestion is this bound).
MAX_WINDOW_SAMPLES = 200
#: Smallest speed-filter window a suggestion names. Three samples are a plain difference (the
#: order capped at 1); at 1 Hz, where 2.6 s rounds to 3 samples, they gave -3.2 / -4.0 % of
#: discharged / regenerated energy against the declared model on the true motion, five
#: samples (order 3, 4 s) -1.6 / -2.6 % (``bench/bench_rates.py``, SYNTHETIC, 17 Dec 2026).
MIN_FILTER_WINDOW_SAMPLES = 5


def odd_window(span_s: float, interval_s: float, minimum: int = 3) -> int:
    """The odd sample count (``minimum`` to :data:`MAX_WINDOW_SAMPLES` - 1) whose window spans
    closest to ``span_s`` at ``interval_s``: the nearest even number of intervals, plus one."""
    half = round(min(span_s / interval_s, MAX_WINDOW_SAMPLES) / 2.0)
    n = 2 * int(half) + 1
    while n > MAX_WINDOW_SAMPLES:
        n -= 2
    return max(n, minimum)


@dataclass(frozen=True)
class WindowFit:
    """The estimator's windows at the measured sample intervals, and the values that would fit.

    Attributes:
        median_interval_s: Median interval between accepted velocity samples [s].
        power_median_interval_s: Median interval between accepted DC power samples [s]
            (None: not known).
        filter_window_span_s: Time span of ``estimator.filter_window_samples`` there [s].
        fits: The span is within :data:`SPAN_TOLERANCE` of :data:`DESIGN_FILTER_SPAN_S` (or
            no other window is closer at this rate) and ``max_gap_s`` holds at least
            :data:`MIN_GAP_INTERVALS` intervals of either stream.
        suggested: Parameter name (without ``estimator.``) -> value giving the design spans at
            these intervals.
        current: The same parameters as set.
        problems: What does not fit, one clause each (empty when it fits).
    """

    median_interval_s: float
    power_median_interval_s: float | None
    filter_window_span_s: float
    fits: bool
    suggested: dict[str, float | int]
    current: dict[str, float | int]
    problems: tuple[str, ...]

    def changes(self) -> dict[str, float | int]:
        """The suggested values that differ from the current ones."""
        return {k: v for k, v in self.suggested.items() if v != self.current[k]}

    def note(self) -> str | None:
        """One line for a report's ``notes`` (None when the windows fit the rates)."""
        if self.fits:
            return None
        rates = f'velocity every {self.median_interval_s:.3g} s'
        if self.power_median_interval_s is not None:
            rates += f', dc_power every {self.power_median_interval_s:.3g} s'
        values = ', '.join(f'estimator.{k} {v:g}' for k, v in self.changes().items())
        return f'{rates}: ' + '; '.join(self.problems) + f'; for these rates set {values}'

    def block(self) -> dict[str, object]:
        """The report's ``sampling`` block."""
        return {'velocity_median_interval_s': self.median_interval_s,
                'dc_power_median_interval_s': self.power_median_interval_s,
                'filter_window_span_s': self.filter_window_span_s,
                'design_filter_span_s': DESIGN_FILTER_SPAN_S,
                'fits': self.fits,
                'suggested': dict(self.suggested)}


def _interval(value: float, what: str) -> float:
    dt = float(value)
    if not (dt > 0.0 and dt < float('inf')):
        raise ValueError(f'median {what} interval must be positive and finite, got {dt!r}')
    return dt


def window_fit(median_interval_s: float, filter_window_samples: int, polynomial_order: int,
               derivative_window_samples: int, max_gap_s: float,
               power_median_interval_s: float | None = None) -> WindowFit:
    """Check the windows at the median sample intervals and suggest values for the design spans.

    Args:
        median_interval_s: Median interval between accepted velocity samples [s] (> 0).
        filter_window_samples: ``estimator.filter_window_samples``.
        polynomial_order: ``estimator.filter_polynomial_order``.
        derivative_window_samples: ``estimator.derivative_window_samples``.
        max_gap_s: ``estimator.max_gap_s`` [s]: it bounds the velocity *and* the DC power
            intervals that are bridged.
        power_median_interval_s: Median interval between accepted DC power samples [s]
            (None: not checked).

    Raises:
        ValueError: A median interval is not a positive finite number.
    """
    dt = _interval(median_interval_s, 'sample')
    dtp = None if power_median_interval_s is None else _interval(power_median_interval_s,
                                                                 'dc_power')
    span = (filter_window_samples - 1) * dt
    problems = []
    lo, hi = SPAN_TOLERANCE
    n = odd_window(DESIGN_FILTER_SPAN_S, dt, MIN_FILTER_WINDOW_SAMPLES)
    # Outside the band, and another window would be closer (at a very slow or very fast rate
    # no window reaches it: the nearest one is then as good as it gets).
    if (not lo * DESIGN_FILTER_SPAN_S <= span <= hi * DESIGN_FILTER_SPAN_S
            and filter_window_samples != n):
        problems.append(f'the speed filter\'s {filter_window_samples} samples span {span:.3g} s, '
                        f'designed for {DESIGN_FILTER_SPAN_S:g} s')
    for interval, stream in ((dt, 'velocity'), (dtp, 'dc_power')):
        if interval is not None and max_gap_s < MIN_GAP_INTERVALS * interval:
            problems.append(f'max_gap_s {max_gap_s:g} s is shorter than {MIN_GAP_INTERVALS:g} '
                            f'{stream} intervals, so most of them count as gaps')
    longest = max(dt, dtp or 0.0)
    suggested: dict[str, float | int] = {
        'filter_window_samples': n,
        # A polynomial needs fewer coefficients than samples; keep at least two spare.
        'filter_polynomial_order': max(1, min(polynomial_order, n - 2)),
        'derivative_window_samples': odd_window(DESIGN_DERIVATIVE_SPAN_S, dt),
        'max_gap_s': round(max(max_gap_s, GAP_INTERVALS * longest), 3),
    }
    current: dict[str, float | int] = {
        'filter_window_samples': filter_window_samples,
        'filter_polynomial_order': polynomial_order,
        'derivative_window_samples': derivative_window_samples, 'max_gap_s': max_gap_s}
    return WindowFit(dt, dtp, span, not problems, suggested, current, tuple(problems))

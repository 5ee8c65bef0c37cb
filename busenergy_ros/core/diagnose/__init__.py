"""Diagnose the power residual of a trip, attribute it to missing physical effects, learn them.

The ``diagnose`` tool's method (CONTRACT sections 4 and 5), one module per job:

- :mod:`.series` -- the trip as the diagnosis sees it (zero-lag speed and acceleration,
  position, paired measured power, stops) and the residual's statistics;
- :mod:`.spec` -- what is predicted with: model, route, piecewise-constant overrides over time,
  a time shift; :func:`predict` through the full model;
- :mod:`.grade` -- the grade-correction profile over distance and its stretches;
- :mod:`.effects` -- the effect library, one class per effect (:data:`EFFECTS`);
- :mod:`.selection` -- which effects the evidence supports (:func:`diagnose`);
- :mod:`.evaluation` -- the learned model replayed causally on another trip
  (:func:`before_after`).

Everything is SI; powers in W (positive = drawn from the battery), times in s from the bag's
first message, distances in m along the trip.
"""
from __future__ import annotations

from busenergy_ros.core.diagnose.effects import (
                                                 EFFECT_NAMES,
                                                 EFFECTS,
                                                 ROUTE_KIND,
                                                 TRIP_KIND,
                                                 Effect,
                                                 Fit,
                                                 effective_efficiencies,
)
from busenergy_ros.core.diagnose.evaluation import before_after
from busenergy_ros.core.diagnose.grade import (
                                                 grade_profile,
                                                 grade_windows,
                                                 route_with_grades,
)
from busenergy_ros.core.diagnose.selection import TIMING_MIN_S, Diagnosis, diagnose, learned_values
from busenergy_ros.core.diagnose.series import (
                                                 POWER_PAIRING_S,
                                                 DiagnoseError,
                                                 Series,
                                                 autocorrelation_time_s,
                                                 build_series,
                                                 centred_line,
                                                 energies_j,
                                                 noise_std_w,
                                                 segment_residual,
)
from busenergy_ros.core.diagnose.spec import Piecewise, Spec, predict

__all__ = ['EFFECTS', 'EFFECT_NAMES', 'POWER_PAIRING_S', 'ROUTE_KIND', 'TRIP_KIND',
           'DiagnoseError', 'Diagnosis', 'Effect', 'Fit', 'Piecewise', 'Series', 'Spec',
           'autocorrelation_time_s', 'before_after', 'build_series', 'centred_line', 'diagnose',
           'effective_efficiencies', 'energies_j', 'grade_profile', 'grade_windows',
           'TIMING_MIN_S', 'learned_values', 'noise_std_w', 'predict', 'route_with_grades',
           'segment_residual']

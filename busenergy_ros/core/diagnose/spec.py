"""What the diagnosis predicts with: the model, the route, and what the model has no slot for.

A :class:`Spec` is the declared model with the effects found so far applied. Constant effects
are model fields (``aux_power_w``, ``mass_kg``, ...); effects that change within a trip are
:class:`Piecewise` overrides of a model field over time (passenger mass per stop-to-stop
segment, an aux load switching on and off); a time shift is ``lag_s``; a grade is in the route.
:func:`predict` evaluates the *full* model (loss map, torque limit, regeneration cap) at the
series' samples, so a fit sees exactly what the estimator will do.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.diagnose.series import BoolArray, FloatArray, Series
from busenergy_ros.core.model import VehicleModel
from busenergy_ros.core.route import Route


@dataclass(frozen=True)
class Piecewise:
    """A model field that is piecewise constant over time.

    Attributes:
        field: The :class:`~busenergy_ros.core.model.VehicleModel` field (e.g. ``mass_kg``).
        breaks_s: Times where a new piece begins (sorted) [s]; ``len(values) - 1`` of them.
        values: The field's value in each piece (SI).
    """

    field: str
    breaks_s: tuple[float, ...]
    values: tuple[float, ...]

    def index(self, t_s: FloatArray) -> npt.NDArray[np.intp]:
        """Piece of each time."""
        return np.searchsorted(np.asarray(self.breaks_s, dtype=np.float64), t_s, side='right')

    def at(self, t_s: FloatArray) -> FloatArray:
        """The value at each time."""
        return np.asarray(self.values, dtype=np.float64)[self.index(t_s)]

    def windows(self, t_start_s: float, t_end_s: float) -> list[tuple[float, float, float]]:
        """``(t_start, t_end, value)`` of every piece clipped to the trip."""
        edges = [t_start_s, *self.breaks_s, t_end_s]
        return [(float(a), float(b), float(v))
                for a, b, v in zip(edges[:-1], edges[1:], self.values, strict=False)]


@dataclass(frozen=True)
class Spec:
    """The model the diagnosis predicts with.

    Attributes:
        model: The vehicle model (mass, aux, f_r, wind, regen limits, efficiency scales).
        route: Route for the grade (None: flat).
        lag_s: Measured power lags the (zero-lag) prediction by this [s].
        varying: Piecewise-constant overrides of model fields over time.
    """

    model: VehicleModel
    route: Route | None = None
    lag_s: float = 0.0
    varying: tuple[Piecewise, ...] = ()

    def with_model(self, **changes: float) -> Spec:
        """A copy with model fields replaced."""
        return replace(self, model=self.model.with_changes(**changes))

    def with_varying(self, piece: Piecewise | None, field: str) -> Spec:
        """A copy with the override of ``field`` replaced by ``piece`` (None: removed)."""
        rest = tuple(p for p in self.varying if p.field != field)
        return replace(self, varying=rest + ((piece,) if piece is not None else ()))

    def varying_of(self, field: str) -> Piecewise | None:
        """The override of ``field``, if any."""
        return next((p for p in self.varying if p.field == field), None)


def predict(series: Series, spec: Spec, grade_delta: float | FloatArray = 0.0) -> FloatArray:
    """Zero-lag DC-power prediction [W] of ``spec`` at the series samples.

    ``grade_delta`` (scalar or per sample) is added to the route's grade.
    """
    grade = (spec.route.grade_at(series.s_m) if spec.route is not None
             else np.zeros_like(series.s_m))
    if np.any(grade_delta):
        grade = grade + grade_delta
    if not spec.varying:
        p = spec.model.power_w(series.v_mps, series.a_mps2, grade, series.rho)
    else:
        idx = [pc.index(series.t_s) for pc in spec.varying]
        sizes = [len(pc.values) for pc in spec.varying]
        key = np.ravel_multi_index(idx, sizes) if len(idx) > 1 else idx[0]
        p = np.empty_like(series.t_s)
        for k in np.unique(key):
            sel = key == k
            pos = np.unravel_index(int(k), sizes)
            changes = {pc.field: pc.values[int(j)]
                       for pc, j in zip(spec.varying, pos, strict=True)}
            p[sel] = spec.model.with_changes(**changes).power_w(
                series.v_mps[sel], series.a_mps2[sel], grade[sel], series.rho[sel])
    if spec.lag_s:
        p = np.interp(series.t_s - spec.lag_s, series.t_s, p)
    return p


def sse(series: Series, spec: Spec, mask: BoolArray) -> float:
    """Sum of squared residuals of ``spec`` over the samples in ``mask`` [W^2]."""
    r = series.meas_w[mask] - predict(series, spec)[mask]
    return float(np.dot(r, r))


def search(fun: Callable[[float], float], lo: float, hi: float, grid: int = 13,
           x0: float | None = None) -> float:
    """Minimize ``fun`` on [lo, hi]: coarse grid, then bounded Brent around the best point.

    ``x0``: returned when ``fun`` does not depend on x on the grid (the data hold no
    information on the parameter, e.g. a regeneration parameter fitted without braking).
    """
    from scipy.optimize import minimize_scalar
    xs = np.linspace(lo, hi, grid)
    fs = [fun(float(x)) for x in xs]
    if x0 is not None and max(fs) - min(fs) <= 1e-9 * max(abs(min(fs)), 1.0):
        return x0
    k = int(np.argmin(fs))
    a, b = xs[max(k - 1, 0)], xs[min(k + 1, grid - 1)]
    if b <= a:
        return float(xs[k])
    res = minimize_scalar(fun, bounds=(float(a), float(b)), method='bounded',
                          options={'xatol': (hi - lo) * 1e-4})
    return float(res.x) if res.fun <= fs[k] else float(xs[k])

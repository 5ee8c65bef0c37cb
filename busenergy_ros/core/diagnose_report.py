"""The ``diagnose`` computation on decoded trips: diagnosis, learned parameters, report.

What ``diagnose BAG --params P --report OUT`` computes, without the command line and without
any I/O, so that the tool and the fleet batch (``fleet --diagnose``, one diagnosis per manifest
row) run the same code: the tool reads the bags and files, calls :func:`diagnose_trip` and
writes the outputs. The method itself is :mod:`busenergy_ros.core.diagnose`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from busenergy_ros.core import diagnose as D
from busenergy_ros.core.estimator import FilterSettings
from busenergy_ros.core.model import VehicleModel
from busenergy_ros.core.params import validate_params
from busenergy_ros.core.plausibility import off_by_unit
from busenergy_ros.core.replay import (ReplayResult, TripSignals, power_checks,
                                      replay_vectorized, route_checks, score, speed_checks)
from busenergy_ros.core.route import Route
from busenergy_ros.core.settings import Settings


@dataclass(frozen=True)
class DiagnoseOutcome:
    """Everything :func:`diagnose_trip` found.

    Attributes:
        report: The JSON report (CONTRACT section 5; non-finite floats are None).
        values: The complete learned parameters (dotted names, validated): what
            ``--learned DIR`` writes as ``DIR/params.yaml``.
        diagnosis: The diagnosis (effects, fitted model).
        series: The diagnosed trip's aligned series.
        before: Replay of the evaluation trip with the declared model.
        after: Replay of the evaluation trip with the learned effects.
        learned_route: The route with the learned effects (a learned grade), or the declared one.
        route_changed: True when an effect changed the route (``--learned`` writes route.csv).
    """

    report: dict[str, Any]
    values: dict[str, Any]
    diagnosis: Any
    series: Any
    before: ReplayResult
    after: ReplayResult
    learned_route: Route | None
    route_changed: bool


def finite(x: Any) -> Any:
    """JSON-safe copy: non-finite floats become None (numpy scalars become floats)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite(v) for v in x]
    if hasattr(x, 'item'):
        return finite(x.item())
    return x


def _blocks(result: ReplayResult, bag: str) -> dict[str, Any]:
    rep = score(result, bag)
    return {'bag': bag, 'energy': rep['energy'], 'power': rep['power'],
            'energy_to_go': rep['energy_to_go'], 'rejected_samples': rep['rejected_samples'],
            'notes': rep['notes']}


def _drop_pct(before: float | None, after: float | None) -> float | None:
    if before is None or after is None or before == 0.0:
        return None
    return 100.0 * (abs(before) - abs(after)) / abs(before)


def diagnose_trip(trip: TripSignals, settings: Settings, *, bag: str,
                  trip2: TripSignals | None = None,
                  evaluate: str | None = None) -> DiagnoseOutcome:
    """Diagnose ``trip`` and report the error before and after (on ``trip2`` when given).

    Args:
        trip: The decoded trip to diagnose (with measured dc_power).
        settings: The declared settings, with the declared route loaded (none: no route);
            where it came from is written into the learned parameters as an absolute path.
        bag: Name of ``trip`` in the report.
        trip2: Another trip over the same route to evaluate the learned effects on.
        evaluate: Name of ``trip2`` in the report.

    Raises:
        DiagnoseError: a trip cannot be diagnosed (the message begins with its name).
        ParamError: the learned parameters leave the allowed ranges.
    """
    filter_settings = FilterSettings.from_settings(settings.estimator)
    model = VehicleModel.from_settings(settings)
    route, route_path = settings.route.route, settings.route.route_path
    declared = settings.values

    def checked_series(name: str, data: TripSignals) -> Any:
        try:
            return D.build_series(data, filter_settings)
        except D.DiagnoseError as err:
            checked_power(name, data)  # a logger fault explains it better (a negated speed)
            raise D.DiagnoseError(f'{name}: {err}') from err

    def checked_power(name: str, data: TripSignals) -> None:
        # A sign-inverted or wrongly scaled dc_power (or a speed in km/h or mph) is a logger
        # fault, not an effect: fitted, it came out as -6000 kg and a drive efficiency of 1.25.
        # So is a speed that is negated or reads standstill while the power regenerates.
        result = replay_vectorized(data, settings, adaptation=False)
        block, notes = power_checks(result)
        _, speed_notes = speed_checks(result, notes)
        # A reversed or another route is no effect either (after the power and speed faults).
        _, route_notes = route_checks(result, notes + speed_notes)
        fault = speed_notes + route_notes
        if block is not None and block['energy_scale'] is not None and (
                block['sign_inverted'] or off_by_unit(block['energy_scale'])
                or block['speed_unit_hint'] or block['regen_missing']):
            fault = notes  # the notes say it in replay's words (each fault here has one)
        if fault:
            raise D.DiagnoseError(f'{name}: ' + '; '.join(fault)
                                  + ' -- not diagnosed: fix the logger first')

    series = checked_series(bag, trip)
    checked_power(bag, trip)
    if trip2 is not None:  # the evaluation trip must be usable too (checked, not kept)
        checked_series(evaluate or 'evaluation trip', trip2)
        checked_power(evaluate or 'evaluation trip', trip2)
    base = D.Spec(model, route)
    diag = D.diagnose(series, base,
                      calibration_uncertainty=settings.diagnose.calibration_uncertainty,
                      refine_calibration=settings.diagnose.refine_calibration)

    # ---- learned parameters -------------------------------------------------------------
    values = D.learned_values(declared, diag)
    lm = settings.powertrain.loss_map_path
    values['powertrain.loss_map_file'] = str(lm.resolve()) if lm is not None else ''
    route_changed = any(getattr(f.effect, 'changes_route', False) for f in diag.effects)
    learned_route = diag.spec.route if route_changed else route
    if route_changed:
        values['route_file'] = 'route.csv'
    else:
        values['route_file'] = str(Path(route_path).resolve()) if route_path else ''
    values = validate_params(values)
    # The learned settings keep the loaded loss map (the same file, now named absolute).
    learned = dataclasses.replace(settings.with_values(values), base_dir=Path.cwd(), path=None)

    # ---- before / after -----------------------------------------------------------------
    eval_trip = trip2 if trip2 is not None else trip
    eval_bag = evaluate or bag
    before_res, after_res, reestimated = D.before_after(
        eval_trip, settings, route, learned, learned_route, diag, causal=trip2 is not None)
    before = _blocks(before_res, eval_bag)
    after = _blocks(after_res, eval_bag)
    eb, ea = before['energy'], after['energy']
    improvement = {k: _drop_pct(eb.get(k), ea.get(k))
                   for k in ('discharged_error_pct', 'regenerated_error_pct', 'net_error_pct')}
    if before['power'] and after['power']:
        improvement['rmse_kw'] = _drop_pct(before['power']['rmse_kw'],
                                           after['power']['rmse_kw'])

    effects = []
    for f in diag.effects:
        item: dict[str, Any] = {'name': f.name, 'kind': f.kind,
                                'parameters': {k: float(v) for k, v in f.parameters.items()},
                                'windows': f.windows, 'evidence': f.evidence,
                                **f.report_extra}
        if f.kind == D.TRIP_KIND:
            item['carry_over'] = ('structure: value re-estimated causally on the evaluation '
                                  'trip' if trip2 is not None else 'structure')
        else:
            item['carry_over'] = 'value'
        effects.append(item)
    if not effects:
        effects = [{'name': 'none', 'kind': 'none', 'parameters': {}, 'windows': [],
                    'evidence': {'candidates_tested': float(len(D.EFFECTS))}}]
    report = {
        'bag': bag,
        'diagnosed_on': bag,
        'evaluated_on': eval_bag,
        'before': before,
        'after': after,
        'improvement_pct': improvement,
        'effects': effects,
        'carry_over': {f.name: f.kind for f in diag.effects},
        'reestimated_on_evaluation': reestimated,
        'noise_std_w': diag.noise_w,
        'calibration': {**diag.calibration,
                        'refined_relative_change': dict(diag.refinement)},
        'timing': diag.timing,
        'residual_autocorrelation_s': diag.tau_s,
        'residual_segments': [s for s in diag.residual_segments if s['significant']],
        'candidates': diag.candidates,
        'learned_parameters': {k: values[k] for k in values
                               if values[k] != declared.get(k)},
    }
    return DiagnoseOutcome(finite(report), values, diag, series, before_res, after_res,
                           learned_route, route_changed)

"""``learn_route BAG [BAG ...] --params P --out DIR``: learn how a route is really driven.

From recorded trips on one route (CONTRACT section 4) it learns the cruise speed along the route
per distance bin, where the bus really stands still (declared stops, signals, congestion) with
the share of trips that stop there and for how long, and the spread of these between trips
(:mod:`busenergy_ros.core.route_learning`). When the trips differ systematically by the time of
day (peak / off-peak) the classes are learned apart.

Writes, all or nothing (:class:`~busenergy_ros.tools.common.Outputs`: checked before, hidden
temporaries renamed together at the end; never over a file learn_route did not write):

- ``DIR/route.csv``: the declared route (its four columns, resampled onto the learned rows)
  plus the learned columns ``<column>@<class>`` (``speed_mps``, ``speed_std_mps``,
  ``stop_probability``, ``dwell_s``, ``dwell_std_s``, ``energy_std_j``); any route reader that
  ignores optional columns still reads it as the declared route;
- ``DIR/params.yaml``: the complete parameters of ``--params`` with ``route_file: route.csv``,
  the learned ``energy_to_go.accel_mps2`` / ``decel_mps2`` and ``energy_to_go.classes``,
  ``energy_to_go.observed_ratio_prior_fraction`` chosen leave-one-out on the learning trips
  (0 = off) and the loss map path made absolute, loadable as it is by
  ``estimator`` and ``replay``;
- ``DIR/learn_route.json``: trips used and refused (with the reason), classes, notes.

A trip that does not match the route (distance, declared stops) is refused with the reason on
stderr and in the JSON; if no trip is left, exit 2 and nothing is written.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from busenergy_ros.tools.common import EXIT_OK, Outputs, ToolError, make_parser, run_tool

PROG = 'learn_route'


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    parser = make_parser(PROG, 'Learn how a route is really driven (speed along the route, '
                               'stops, dwell, their spread; peak/off-peak classes) from '
                               'recorded trips, for energy_to_go.')
    parser.add_argument('bags', nargs='+', metavar='BAG', help='trip bags on the route')
    parser.add_argument('--params', required=True, help='parameters YAML (estimator)')
    parser.add_argument('--out', required=True, help='output directory')
    parser.add_argument('--route', help='route CSV (default: route_file of --params)')
    parser.add_argument('--peak-hours', default=None,
                        help='peak windows of the time of day, UTC, HH:MM-HH:MM joined by + '
                             '(e.g. 06:30-09:30+15:30-19:00), an override: trips starting there '
                             'are learned apart when they differ systematically; "" for one '
                             'class; default: the classes are found in the trips\' durations '
                             'and their windows from the trips\' start times')
    parser.add_argument('--quiet', action='store_true', help='no summary on stdout')
    return parser


def _body(argv: list[str]) -> int:
    from busenergy_ros import bagio
    from busenergy_ros.core.adaptation import OnlineAdapter
    from busenergy_ros.core.energy_to_go import ProfileSettings, parse_class_schedule
    from busenergy_ros.core.estimator import FilterSettings
    from busenergy_ros.core.model import VehicleModel
    from busenergy_ros.core.params import load_params_file, params_to_yaml
    from busenergy_ros.core.route import ROUTE_HEADER
    from busenergy_ros.core.route_learning import (ADAPT_STRIDE, LearnError,
                                                   RouteMismatchError, TripInput, learn,
                                                   summary)
    from busenergy_ros.core.settings import load_settings
    args = build_parser().parse_args(argv)
    params = load_params_file(args.params)
    if not (args.route or params['route_file']):
        raise ToolError(f'{PROG}: no route: give --route or set route_file in {args.params}')
    settings = load_settings(params, route_override=args.route)
    route, route_path = settings.route.route, settings.route.route_path
    assert route is not None and route_path is not None  # a route file was named
    if len(set(args.bags)) != len(args.bags):
        raise ToolError(f'{PROG}: a bag is given twice')
    trips: list[tuple[str, TripInput]] = []
    synthetic = False
    for bag in args.bags:
        trip = bagio.read_trip(bag, min_velocity_messages=2)
        synthetic |= trip.synthetic
        trips.append((str(bag), trip))
    model = VehicleModel.from_settings(settings)
    try:
        peak = (None if args.peak_hours is None
                else parse_class_schedule(f'peak@{args.peak_hours}')[0][1]
                if args.peak_hours.strip() else [])
    except ValueError as err:
        raise ToolError(f'{PROG}: --peak-hours: {err}') from err
    try:
        ad, etg = settings.adaptation, settings.energy_to_go
        adapter = (OnlineAdapter(model, settings.vehicle.max_payload_kg,
                                 ad.forgetting_factor ** ADAPT_STRIDE, ad.initial_mass_std_kg)
                   if ad.enabled else None)
        result = learn(route, trips, model, FilterSettings.from_settings(settings.estimator),
                       ProfileSettings.from_settings(etg), peak, adapter,
                       etg.model_error_pct / 100.0, etg.band_coverage_nominal)
    except RouteMismatchError as err:  # the trip's fault or the route file's: name both
        raise ToolError(f'{PROG}: {err} [route {route_path}]') from err
    except LearnError as err:
        raise ToolError(f'{PROG}: {err}') from err
    for _bag, reason in result.refused:
        print(f'{PROG}: refused {reason}', file=sys.stderr)
    values = settings.values
    lm = settings.powertrain.loss_map_path
    values['powertrain.loss_map_file'] = str(lm.resolve()) if lm is not None else ''
    values['route_file'] = 'route.csv'
    for key, learned in (('energy_to_go.accel_mps2', result.accel_mps2),
                         ('energy_to_go.decel_mps2', result.decel_mps2)):
        if math.isfinite(learned):
            values[key] = round(min(max(learned, 0.05), 5.0), 3)
    values['energy_to_go.classes'] = result.schedule_text
    # The observed-consumption ratio: its weight chosen leave-one-out on the learning trips
    # (0 = off when the ratio's noise, the kinetic energy swinging between acceleration and
    # regeneration, costs more than the trip-to-trip level it tracks).
    values['energy_to_go.observed_ratio_prior_fraction'] = result.observed_prior_fraction
    report = summary(result)
    report['params'] = str(args.params)
    report['declared_route'] = str(route_path)
    if synthetic:
        report['data'] = ('SYNTHETIC data: these bags were generated by busenergy_ros.synth, '
                          'not measured on a bus')
    comments = (f'# Learned by learn_route from {len(result.trips)} trip(s) on '
                f'{Path(route_path).name}; route_file holds the learned driving profile.\n')
    out = Path(args.out)
    with Outputs(PROG, inputs=[*args.bags, args.params, route_path,
                               params.resolve('powertrain.loss_map_file')]) as outputs:
        route_tmp = outputs.file(out / 'route.csv', 'csv', signature=','.join(ROUTE_HEADER))
        outputs.file(out / 'params.yaml', 'yaml')
        outputs.file(out / 'learn_route.json', 'json')
        result.route.to_csv(route_tmp)
        outputs.write_text(out / 'params.yaml', params_to_yaml(values, comments=comments))
        outputs.write_json(out / 'learn_route.json', report)
    if not args.quiet:
        print(f'learned {len(result.trips)} trip(s), refused {len(result.refused)}; classes: '
              + ', '.join(f'{c.name} ({len(result.class_trips[c.name])} trips, '
                          f'{c.stop_probability.sum():.1f} expected stops)'
                          for c in result.classes))
        for note in result.notes:
            print(f'note: {note}')
        print(f'wrote {args.out}/route.csv, params.yaml, learn_route.json')
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """Entry point (``ros2 run busenergy_ros learn_route`` / ``python -m busenergy_ros``)."""
    return run_tool(PROG, _body, argv)


if __name__ == '__main__':
    sys.exit(main())

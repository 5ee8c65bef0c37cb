"""The model and the estimator against an independent plant: Eclipse SUMO (SYNTHETIC trips).

SUMO drives a bus along a signalised corridor and powers it with its own Energy model
(``busenergy_ros/synth/sumo_plant.py``); nothing of the project's generator is involved. The
tolerances are the issues' and the measured values (``bench/bench_sumo_plant.py``, README).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip('sumo', reason='needs the eclipse-sumo wheel (requirements-test.txt)')

from busenergy_ros.core.replay import run_replay  # noqa: E402
from busenergy_ros.core.settings import load_settings  # noqa: E402
from busenergy_ros.synth import sumo_plant  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / 'config' / 'estimator.yaml'


@pytest.fixture(scope='module')
def trips(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """SUMO's trips, seed 11: an IDM driver and a Krauss driver without dawdling."""
    home = sumo_plant.sumo_home()
    work = tmp_path_factory.mktemp('sumo')
    sumo_plant.build_network(work, home)
    return {follow: sumo_plant.simulate_trip(work, home, 11, follow, 0.0, 0.1)[:4]
            for follow in ('IDM', 'Krauss')}


@pytest.fixture(scope='module')
def settings() -> Any:
    return load_settings(CONFIG, overrides=sumo_plant.declared_overrides())


def split_j(power_w: np.ndarray, held_s: np.ndarray) -> tuple[float, float]:
    return (float(np.sum(np.maximum(power_w, 0.0) * held_s)),
            float(np.sum(np.maximum(-power_w, 0.0) * held_s)))


def test_the_trips_are_a_bus_in_city_traffic(trips: dict[str, Any]) -> None:
    for follow, (t, v, a, p) in trips.items():
        assert 450.0 < t[-1] < 900.0, follow  # 3 km with six stops and lights
        np.testing.assert_allclose(np.diff(t), 0.1, atol=1e-6)
        assert np.sum(v * 0.1) == pytest.approx(3000.0, rel=0.02)
        stands = int(np.sum(np.diff((v < 0.1).astype(int)) == 1))
        assert stands >= 6, follow  # at least the six stops
        assert v.max() <= 13.9 and a.min() < -0.5 and a.max() > 0.5
        # SUMO's power: the 3 kW auxiliary load while standing, regeneration while braking.
        assert np.median(p[v < 0.01]) == pytest.approx(3000.0, rel=1e-3)
        assert p.min() < -50e3 and p.max() > 100e3


def test_declared_model_reproduces_sumos_energy_model(trips: dict[str, Any],
                                                      settings: Any) -> None:
    """Two implementations of the same physics on the same trip: the declared model on SUMO's
    speed and step acceleration against SUMO's own power (measured: -0.06 … -0.07 %
    discharged, -0.10 … -0.12 % regenerated; SUMO's kinetic term differs in the last bits)."""
    t, v, _, p = trips['IDM']
    model = run_replay(sumo_plant.sensor_trip(t, v, p, 0.0, 11), settings,
                       adaptation=False).live.model
    for follow, (t, v, a, p) in trips.items():
        held = np.diff(t)
        ours = split_j(sumo_plant.floor_power_w(model, v, a)[1:], held)
        sumo = split_j(p[1:], held)
        for mine, theirs in zip(ours, sumo, strict=True):
            assert mine == pytest.approx(theirs, rel=0.002), follow
    # Pairing the step acceleration with the step's end speed instead of its mean adds
    # m * dt/2 * sum(a^2 dt) to the wheel energy: the net comes out 2-3 % high.
    t, v, a, p = trips['Krauss']
    d_end, r_end = split_j(model.power_w(v, a, np.zeros_like(v),
                                         np.full(len(v), sumo_plant.SUMO_RHO))[1:], np.diff(t))
    d_sumo, r_sumo = split_j(p[1:], np.diff(t))
    assert d_end - r_end > 1.02 * (d_sumo - r_sumo)


def test_plant_events_change_mass_at_stops_and_aux_at_a_time(
        tmp_path: Path, trips: dict[str, Any], settings: Any) -> None:
    """Passengers and the HVAC changing within a trip (SUMO under TraCI): the mass as the bus
    leaves stops 1 and 3, the aux load at 300 s. The driving is the same trip's to the bit (the
    car-following does not see the mass); SUMO's power follows the changes exactly as the
    declared model with the plant's per-step mass and aux load predicts (energy within 0.2 %,
    as without events)."""
    home = sumo_plant.sumo_home()
    sumo_plant.build_network(tmp_path, home)
    events = (sumo_plant.PlantEvent(1, None, {'mass_kg': 17000.0}),
              sumo_plant.PlantEvent(3, None, {'mass_kg': 19500.0}),
              sumo_plant.PlantEvent(None, 300.0, {'aux_power_w': 9000.0}))
    sim, states = sumo_plant.simulate_trip_with_events(tmp_path, home, 11, 'IDM', 0.0, 0.1,
                                                       events=events)
    t0, v0, _, p0 = trips['IDM']
    np.testing.assert_array_equal(sim.speed_mps, v0)
    np.testing.assert_array_equal(states.t_s, sim.t_s)
    # The mass steps where the bus leaves a stop, as it moves off (measured: from 0.3 s after
    # its last standstill sample, at 0.3 m/s: the stop ends in TraCI as the bus rolls), the aux
    # at 300 s.
    steps = np.flatnonzero(np.diff(states.mass_kg)) + 1
    assert states.mass_kg[steps].tolist() == [17000.0, 19500.0]
    for k in steps:
        stood = np.flatnonzero(v0[:k] < 0.01)[-1]
        assert sim.t_s[k] - sim.t_s[stood] <= 0.5 and v0[k] < 0.5
    aux_step = np.flatnonzero(np.diff(states.aux_power_w)) + 1
    assert len(aux_step) == 1 and 300.0 <= sim.t_s[aux_step[0]] < 300.3
    standing = (v0 < 0.01) & (sim.t_s > 310.0)
    assert np.median(sim.power_w[standing]) == pytest.approx(9000.0, rel=1e-3)
    # SUMO's power against the declared model with the plant's state at every step.
    model = run_replay(sumo_plant.sensor_trip(t0, v0, p0, 0.0, 11), settings,
                       adaptation=False).live.model
    ours = np.empty(len(sim.t_s))
    for mass in np.unique(states.mass_kg):
        for aux in np.unique(states.aux_power_w):
            sel = (states.mass_kg == mass) & (states.aux_power_w == aux)
            m = model.with_changes(mass_kg=mass, aux_power_w=aux,
                                   rotating_mass_factor=1.0 + 300.0 / mass)
            mid = np.concatenate((sim.speed_mps[:1], 0.5 * (sim.speed_mps[1:]
                                                            + sim.speed_mps[:-1])))
            ours[sel] = m.power_w(mid[sel], sim.accel_mps2[sel], 0.0, sumo_plant.SUMO_RHO)
    held = np.diff(sim.t_s)
    for mine, theirs in zip(split_j(ours[1:], held), split_j(sim.power_w[1:], held),
                            strict=True):
        assert mine == pytest.approx(theirs, rel=0.002)
    assert split_j(sim.power_w[1:], held)[0] > 1.1 * split_j(p0[1:], np.diff(t0))[0]


def bias_pp(trip: Any, settings: Any, t: np.ndarray, v: np.ndarray, a: np.ndarray
            ) -> tuple[float, float, float]:
    """The streaming estimator's error minus the floor's [pp], on the time it predicts."""
    result = run_replay(trip, settings, adaptation=False)
    held = np.where((t[:-1] >= result.t_s[0] - 1e-9) & (t[1:] <= result.t_s[-1] + 1e-9),
                    np.diff(t), 0.0)
    md, mr = split_j(trip.power_w[1:], held)
    fd, fr = split_j(sumo_plant.floor_power_w(result.live.model, v, a)[1:], held)
    est = result.live.estimator
    d, r = est.predicted.discharged_j, est.predicted.regenerated_j
    return (100.0 * (d - fd) / md, 100.0 * (r - fr) / mr,
            100.0 * ((d - r) - (fd - fr)) / (md - mr))


@pytest.mark.parametrize('follow', ['IDM', 'Krauss'])
def test_declared_loss_map_model_reproduces_mmpevem(tmp_path: Path, follow: str) -> None:
    """SUMO's loss-map model (MMPEVEM) with the project's dynamometer map in SUMO's format
    (``sumo_plant.mmpevem_loss_map``: a wrong axis order gives -51 % here) against the declared
    loss-map model on the same trip (measured: IDM -0.40 % discharged, -0.003 % regenerated;
    Krauss, braking at -3 m/s^2 into every stop, -0.31 % and +0.003 %).

    Braking into a stop at the full 2500 N m, MMPEVEM's losses exceed what the motion returns
    and it draws 75-84 kW: paper eq. 7 on the braking side, which the declared model follows
    since 25 Dec 2026 (clamped to 0 before: -0.53 % and -1.86 % discharged). What is left is
    MMPEVEM's motor loss below 0.05 m/s, where the declared model counts the auxiliary load
    only."""
    from busenergy_ros.core.powertrain import LossMap
    map_csv = CONFIG.parent / 'loss_map.csv'
    home = sumo_plant.sumo_home()
    sumo_plant.build_network(tmp_path, home)
    t, v, a, p, _ = sumo_plant.simulate_trip(tmp_path, home, 11, follow, 0.0, 0.1,
                                             loss_map=LossMap.from_csv(map_csv))
    settings = load_settings(CONFIG, overrides=sumo_plant.declared_overrides(
        loss_map_file=map_csv))
    model = run_replay(sumo_plant.sensor_trip(t, v, p, 0.0, 11), settings,
                       adaptation=False).live.model
    held = np.diff(t)
    d_ours, r_ours = split_j(sumo_plant.floor_power_w(model, v, a)[1:], held)
    d_sumo, r_sumo = split_j(p[1:], held)
    assert d_ours == pytest.approx(d_sumo, rel=0.006)
    assert r_ours == pytest.approx(r_sumo, rel=0.001)
    assert r_sumo > 0.2 * d_sumo  # a city trip that regenerates


def test_estimator_meets_the_fidelity_target_on_a_smooth_driver(trips: dict[str, Any],
                                                                settings: Any) -> None:
    """Issue 14's target, +-0.2 pp of the floor, from 10 Hz speed with sigma 0.05 m/s noise and
    1.5 kW power noise, on SUMO's IDM driver (measured: -0.09 / -0.08 / -0.09 pp)."""
    t, v, a, p = trips['IDM']
    for k, bias in enumerate(bias_pp(sumo_plant.sensor_trip(t, v, p, 0.05, 11), settings,
                                     t, v, a)):
        assert abs(bias) <= 0.2, (k, bias)


def test_instant_acceleration_steps_cost_the_smoothing(trips: dict[str, Any],
                                                       settings: Any) -> None:
    """Krauss without dawdling steps the acceleration instantly (1 m/s^2 to 0, 0 to -3 m/s^2):
    the 2.6 s filter smears every step, and the split loses energy in both directions
    (measured -0.69 / -1.15 / -0.27 pp at sigma 0.03 m/s; README, *Power fidelity on an
    independent plant*). Bounded here so that a regression shows; not the target."""
    t, v, a, p = trips['Krauss']
    d, r, n = bias_pp(sumo_plant.sensor_trip(t, v, p, 0.03, 11), settings, t, v, a)
    assert abs(d) <= 1.5 and abs(r) <= 1.5 and abs(n) <= 0.5


def test_diagnose_finds_an_aux_load_on_sumos_trips(tmp_path: Path) -> None:
    """``diagnose A --evaluate B`` as a user runs it, on SUMO trips whose plant draws 6 kW
    (A) and 4 kW (B) more auxiliary power than declared (measured: aux_power 9.04 kW for
    9 kW, B -16.8 % -> -1.3 % net; bench/bench_sumo_plant.py)."""
    import json

    from busenergy_ros.bagio import SYNTHETIC_KEY, write_trip_bag
    from busenergy_ros.core.params import load_params_file, params_to_yaml
    from busenergy_ros.tools.diagnose import main as diagnose_main
    home = sumo_plant.sumo_home()
    work = tmp_path / 'sumo'
    work.mkdir()
    sumo_plant.build_network(work, home)
    for which, seed, aux in (('A', 11, 9000.0), ('B', 12, 7000.0)):
        t, v, _, p, _ = sumo_plant.simulate_trip(work, home, seed, 'IDM', 0.0, 0.1,
                                                 {**sumo_plant.VEHICLE, 'aux_power_w': aux})
        write_trip_bag(tmp_path / which, sumo_plant.sensor_trip(t, v, p, 0.05, seed),
                       custom_data={SYNTHETIC_KEY: 'true'})
    values = {**load_params_file(CONFIG).values, **sumo_plant.declared_overrides()}
    (tmp_path / 'params.yaml').write_text(params_to_yaml(values, comments='SYNTHETIC'))
    report = tmp_path / 'report.json'
    assert diagnose_main([str(tmp_path / 'A'), '--params', str(tmp_path / 'params.yaml'),
                          '--report', str(report), '--evaluate', str(tmp_path / 'B'),
                          '--quiet']) == 0
    out = json.loads(report.read_text())
    assert [e['name'] for e in out['effects']] == ['aux_power']
    assert out['effects'][0]['parameters']['aux_power_w'] == pytest.approx(9000.0, rel=0.10)
    assert out['before']['energy']['net_error_pct'] < -10.0
    assert abs(out['after']['energy']['net_error_pct']) <= 2.0
    assert abs(out['after']['energy']['regenerated_error_pct']) <= 2.0


def test_diagnose_finds_an_undeclared_hill_on_sumos_trips(tmp_path: Path) -> None:
    """SUMO's corridor with a hill (2.5 % up over 750-1500 m, down over 1750-2500 m) under a
    route declared flat: ``road_grade`` with both stretches (measured 750-1510 m at +2.48 %,
    1750-2510 m at -2.46 %; B's regenerated energy -3.5 % -> -0.3 %). The hill covers half the
    route, which had hidden it from the profile's threshold, and up and down it moves the trip's
    totals by less than the 2 % floor: its relevance is its elevation swing. With the hill
    declared: ``none``."""
    import json

    from busenergy_ros.bagio import SYNTHETIC_KEY, write_trip_bag
    from busenergy_ros.core.params import load_params_file, params_to_yaml
    from busenergy_ros.tools.diagnose import main as diagnose_main
    home = sumo_plant.sumo_home()
    work = tmp_path / 'sumo'
    work.mkdir()
    sumo_plant.build_network(work, home, hill=True)
    for which, seed in (('A', 11), ('B', 12)):
        trip = sumo_plant.simulate_trip(work, home, seed, 'IDM', 0.0, 0.1)
        assert np.max(trip.grade) == pytest.approx(0.025, rel=0.01)
        write_trip_bag(tmp_path / which,
                       sumo_plant.sensor_trip(trip.t_s, trip.speed_mps, trip.power_w, 0.05, seed),
                       custom_data={SYNTHETIC_KEY: 'true'})
    found = {}
    for declared in (False, True):
        route = tmp_path / f'route_{declared}.csv'
        sumo_plant.write_route(route, declared)
        values = {**load_params_file(CONFIG).values, **sumo_plant.declared_overrides(),
                  'route_file': str(route)}
        params = tmp_path / f'params_{declared}.yaml'
        params.write_text(params_to_yaml(values, comments='SYNTHETIC'))
        report = tmp_path / f'report_{declared}.json'
        assert diagnose_main([str(tmp_path / 'A'), '--params', str(params), '--report',
                              str(report), '--evaluate', str(tmp_path / 'B'), '--quiet']) == 0
        found[declared] = json.loads(report.read_text())
    assert [e['name'] for e in found[True]['effects']] == ['none']
    out = found[False]
    assert [e['name'] for e in out['effects']] == ['road_grade']
    windows = sorted((w['s_start_m'], w['s_end_m'], w['grade'])
                     for w in out['effects'][0]['windows'])
    assert len(windows) == 2
    for (a, b, g), (ta, tb, tg) in zip(windows, sumo_plant.HILL_STRETCHES, strict=True):
        assert abs(a - ta) <= 40.0 and abs(b - tb) <= 40.0
        assert g == pytest.approx(tg, rel=0.1)
    assert out['before']['energy']['regenerated_error_pct'] < -2.5
    assert abs(out['after']['energy']['regenerated_error_pct']) <= 1.0
    assert abs(out['after']['energy']['net_error_pct']) <= 1.0


def test_diagnose_names_effects_that_change_within_sumos_trips(tmp_path: Path) -> None:
    """Issue 10's held-out kinds on SUMO's plant under TraCI (``PlantEvent``), with SUMO's
    speed noise at standstill (sigma 0.05 m/s): the HVAC switched on half-way (+6 kW at 300 s;
    B +5 kW at 250 s) is ``aux_power`` with a step, and a group riding from stop 2 to stop 5
    (+3 t; B from stop 1 to 4) is ``mass``; both evaluation trips within +-2 %. Before the stops
    were found under the speed noise both were named ``none`` (B -11.3 % and -4.3 % net)."""
    import json

    from busenergy_ros.bagio import SYNTHETIC_KEY, write_trip_bag
    from busenergy_ros.core.params import load_params_file, params_to_yaml
    from busenergy_ros.tools.diagnose import main as diagnose_main
    home = sumo_plant.sumo_home()
    work = tmp_path / 'sumo'
    work.mkdir()
    sumo_plant.build_network(work, home)
    m0, a0 = sumo_plant.VEHICLE['mass_kg'], sumo_plant.VEHICLE['aux_power_w']
    Ev = sumo_plant.PlantEvent
    cases = {'hvac': ((Ev(None, 300.0, {'aux_power_w': a0 + 6000.0}),),
                      (Ev(None, 250.0, {'aux_power_w': a0 + 5000.0}),)),
             'group': ((Ev(2, None, {'mass_kg': m0 + 3000.0}), Ev(5, None, {'mass_kg': m0})),
                       (Ev(1, None, {'mass_kg': m0 + 3000.0}), Ev(4, None, {'mass_kg': m0})))}
    values = {**load_params_file(CONFIG).values, **sumo_plant.declared_overrides()}
    params = tmp_path / 'params.yaml'
    params.write_text(params_to_yaml(values, comments='SYNTHETIC'))
    found = {}
    for name, events in cases.items():
        for which, seed, ev in (('A', 11, events[0]), ('B', 12, events[1])):
            sim, _ = sumo_plant.simulate_trip_with_events(work, home, seed, 'IDM', 0.0, 0.1,
                                                          events=ev)
            write_trip_bag(tmp_path / f'{name}_{which}',
                           sumo_plant.sensor_trip(sim.t_s, sim.speed_mps, sim.power_w, 0.05,
                                                  seed),
                           custom_data={SYNTHETIC_KEY: 'true'})
        report = tmp_path / f'{name}.json'
        assert diagnose_main([str(tmp_path / f'{name}_A'), '--params', str(params), '--report',
                              str(report), '--evaluate', str(tmp_path / f'{name}_B'),
                              '--quiet']) == 0
        found[name] = json.loads(report.read_text())
    hvac, group = found['hvac'], found['group']
    assert [e['name'] for e in hvac['effects']] == ['aux_power']
    # The step (measured: at 300.3 s, 3.01 -> 9.23 kW; two more steps of 0.3-0.6 kW after it
    # split the rest of the trip, measured 9.56 and 9.01 kW).
    windows = hvac['effects'][0]['windows']
    jumps = [(b['aux_power_w'] - a['aux_power_w'], b['t_start_s'])
             for a, b in zip(windows[:-1], windows[1:], strict=True)]
    jump, at = max(jumps)
    assert abs(at - 300.0) <= 30.0 and jump == pytest.approx(6000.0, rel=0.25)
    assert all(abs(x) <= 1000.0 for x, t in jumps if t != at)
    assert windows[0]['aux_power_w'] == pytest.approx(a0, abs=500.0)
    assert [e['name'] for e in group['effects']] == ['mass']
    for out in (hvac, group):
        assert out['before']['energy']['net_error_pct'] < -3.0
        assert abs(out['after']['energy']['net_error_pct']) <= 2.0
        assert abs(out['after']['energy']['regenerated_error_pct']) <= 2.0

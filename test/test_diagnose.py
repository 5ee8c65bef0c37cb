"""diagnose core: one undeclared effect per SYNTHETIC trip is named, located and learned.

Trips come from the synthetic plant (``busenergy_ros.synth``, its own physics, no estimator
code) on the 3 km short route, with ``PlantConfig.baseline(<one effect>)``. The declared model
is the bundled one *calibrated* to the plant's small known differences (C_d 0.65, f_r 0.0079,
rotating mass 1.025, loss map without its +3 % error, regen cut at the fade's middle), as it
would be after ``fit_coastdown`` and ``fit_loss_map``: what remains is the one effect.

Energy criterion: the causal estimator has errors of its own even on a trip without an effect
(its derivative filter lags, ``doc/diagnose.md``), so the effect's share of an energy error is
the error minus that of the control trip with the same seed; on the evaluation trip (another
seed, and for trip-tied effects another value) that share must drop by >= 70 % wherever it is
at least 2 percentage points before.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from busenergy_ros.core import diagnose as D
from busenergy_ros.core.estimator import FilterSettings, StreamingEstimator, predict_trip
from busenergy_ros.core.model import VehicleModel
from busenergy_ros.core.params import load_params_file, params_to_yaml
from busenergy_ros.core.powertrain import LossMap
from busenergy_ros.core.replay import energy_block, power_block
from busenergy_ros.core.route import Route
from busenergy_ros.core.settings import Settings, load_settings
from busenergy_ros.synth.driver import generate_trip
from busenergy_ros.synth.plant import PlantConfig
from busenergy_ros.synth.route_gen import SHORT_HIDDEN_RAMP, make_route

ROOT = Path(__file__).resolve().parents[1]
SEED_LEARN = 3
SEED_EVAL = 11

CALIBRATED = {'vehicle.drag_coefficient': 0.65, 'vehicle.rolling_resistance_coefficient': 0.0079,
              'vehicle.rotating_mass_factor': 1.025, 'powertrain.regen_min_speed_mps': 1.75}


@dataclass
class Setup:
    params: Settings
    route: Route
    model: VehicleModel
    route_truth: Any


@pytest.fixture(scope='module')
def setup(tmp_path_factory: pytest.TempPathFactory) -> Setup:
    d = tmp_path_factory.mktemp('diag')
    rt = make_route('short')
    rt.write_csv(d / 'route.csv')
    lm = LossMap.from_csv(ROOT / 'config' / 'loss_map.csv')
    LossMap(lm.speeds_rad_s, lm.torques_nm, lm.loss_w / 1.03).to_csv(d / 'loss_map.csv')
    values = dict(load_params_file(ROOT / 'config' / 'estimator.yaml').values)
    values.update(CALIBRATED)
    values['powertrain.loss_map_file'] = 'loss_map.csv'
    values['route_file'] = 'route.csv'
    (d / 'params.yaml').write_text(params_to_yaml(values))
    params = load_settings(d / 'params.yaml')
    assert params.route.route is not None
    return Setup(params, params.route.route, VehicleModel.from_settings(params), rt)


def _diagnose(setup: Setup, trip: Any) -> tuple[D.Series, D.Diagnosis]:
    series = D.build_series(trip, FilterSettings.from_settings(setup.params.estimator))
    return series, D.diagnose(series, D.Spec(setup.model, setup.route))


def _learned(setup: Setup, diag: D.Diagnosis) -> tuple[Settings, Route]:
    values = D.learned_values(setup.params.values, diag)
    values['powertrain.loss_map_file'] = str(setup.params.powertrain.loss_map_path)
    values['route_file'] = ''
    learned = setup.params.with_values(values).with_route(None)
    return learned, diag.spec.route or setup.route


def _errors(res: Any) -> dict[str, float]:
    e = energy_block(res)
    p = power_block(res)
    return {'discharged': e['discharged_error_pct'], 'regenerated': e['regenerated_error_pct'],
            'net': e['net_error_pct'], 'rmse_kw': p['rmse_kw']}


@pytest.fixture(scope='module')
def control_eval(setup: Setup) -> dict[str, float]:
    """Errors of the declared model on the control evaluation trip (no effect)."""
    from busenergy_ros.core.replay import run_replay
    trip, _ = generate_trip(setup.route_truth, PlantConfig.baseline(), seed=SEED_EVAL)
    return _errors(run_replay(trip, setup.params, setup.route))


def _iou(a: tuple[float, float], b: tuple[float, float]) -> float:
    inter = max(0.0, min(a[1], b[1]) - max(a[0], b[0]))
    union = max(a[1], b[1]) - min(a[0], b[0])
    return inter / union


def test_control_trip_gives_none(setup: Setup) -> None:
    trip, _ = generate_trip(setup.route_truth, PlantConfig.baseline(), seed=SEED_LEARN)
    _, diag = _diagnose(setup, trip)
    assert diag.names == ['none']
    assert 800.0 < diag.noise_w < 1250.0  # the plant's power noise is 1 kW


def test_control_trip_with_passenger_load_varying_around_declared(setup: Setup) -> None:
    # Passengers board/alight at every stop but the declared mass is near the trip's mean:
    # still nothing that moves the trip energy by 2 %. (The plant's passenger profile: 75 kg
    # per passenger; on this seed the mass spans about 14.4..15.4 t around 15.1 t.)
    trip, truth = generate_trip(setup.route_truth,
                                PlantConfig.baseline(passenger_profile=True), seed=SEED_LEARN + 1)
    mass_kg = np.asarray(truth.mass_kg)
    declared_kg = setup.model.mass_kg
    assert abs(mass_kg.mean() - declared_kg) < 0.02 * declared_kg  # around the declared mass
    assert mass_kg.std() > 150.0 and np.ptp(mass_kg) > 700.0  # and really varying
    _, diag = _diagnose(setup, trip)
    assert diag.names == ['none']


# name, plant knobs on the learning trip, on the evaluation trip, check of the parameter
CASES = [
    ('aux_power', {'aux_power_w': 8000.0}, {'aux_power_w': 5000.0},
     lambda p: (p['aux_power_w'], 8000.0)),
    ('mass', {'extra_mass_kg': 3000.0}, {'extra_mass_kg': 2000.0},
     lambda p: (p['delta_mass_kg'], 3000.0)),
    ('rolling_resistance', {'rolling_resistance_scale': 1.4},
     {'rolling_resistance_scale': 1.3},
     lambda p: (p['rolling_resistance_coefficient'] - 0.0079, 0.4 * 0.0079)),
    ('headwind', {'headwind_mps': 6.0}, {'headwind_mps': 5.0},
     lambda p: (p['headwind_mps'], 6.0)),
    ('regen_limit', {'max_regen_power_w': 70e3}, {'max_regen_power_w': 70e3},
     lambda p: (p['max_regen_power_w'], 70e3)),
    ('efficiency', {'drive_efficiency_scale': 0.9}, {'drive_efficiency_scale': 0.9},
     lambda p: (1.0 - p['drive_efficiency_scale'], 0.1)),
    ('time_shift', {'power_lag_s': 1.0}, {'power_lag_s': 1.0},
     lambda p: (p['lag_s'], 1.0)),
    ('road_grade', {'hidden_grades': (SHORT_HIDDEN_RAMP,)},
     {'hidden_grades': (SHORT_HIDDEN_RAMP,)},
     lambda p: (p['grade_min'], SHORT_HIDDEN_RAMP[2])),
]


@pytest.mark.slow
@pytest.mark.parametrize('name,learn_knobs,eval_knobs,check', CASES,
                         ids=[c[0] for c in CASES])
def test_one_undeclared_effect(setup: Setup, control_eval: dict[str, float], name: str,
                               learn_knobs: dict[str, Any], eval_knobs: dict[str, Any],
                               check: Any) -> None:
    trip, _ = generate_trip(setup.route_truth, PlantConfig.baseline(**learn_knobs),
                            seed=SEED_LEARN)
    series, diag = _diagnose(setup, trip)
    # 1. The right effect, and only it.
    assert diag.names == [name]
    fit = diag.effects[0]
    assert fit.kind == (D.TRIP_KIND if name in ('aux_power', 'mass', 'rolling_resistance',
                                                 'headwind') else D.ROUTE_KIND)
    # 2. Its parameter within 25 % of the truth.
    got, want = check(fit.parameters)
    assert abs(got - want) <= 0.25 * abs(want), (got, want)
    # 3. Windows: the graded stretch overlaps the true one.
    assert fit.windows
    for w in fit.windows:
        assert set(w) >= {'t_start_s', 't_end_s', 's_start_m', 's_end_m'}
        assert w['t_end_s'] >= w['t_start_s']
    if name == 'road_grade':
        assert len(fit.windows) == 1
        w = fit.windows[0]
        assert _iou((w['s_start_m'], w['s_end_m']), SHORT_HIDDEN_RAMP[:2]) >= 0.5
    # 4. On another trip over the route: the effect's share of the error drops by >= 70 %.
    trip2, _ = generate_trip(setup.route_truth, PlantConfig.baseline(**eval_knobs),
                             seed=SEED_EVAL)
    learned, learned_route = _learned(setup, diag)
    before, after, reest = D.before_after(trip2, setup.params, setup.route, learned,
                                          learned_route, diag, causal=True)
    eb, ea = _errors(before), _errors(after)
    if name == 'time_shift':
        # A lag moves no energy: the effect shows in the power error. The learned artifact
        # (estimator.power_lag_s) labels each prediction with the lagged time, so replay pairs
        # it with the power measured then.
        # Measured: 35.6 -> 6.4 kW. Pinned: the power error drops by >= 70 %.
        assert ea['rmse_kw'] <= 0.3 * eb['rmse_kw'], (eb, ea)
        return
    checked = 0
    for key in ('net', 'regenerated', 'discharged'):
        excess_b = eb[key] - control_eval[key]
        excess_a = ea[key] - control_eval[key]
        if abs(excess_b) >= 2.0:
            checked += 1
            assert abs(excess_a) <= 0.3 * abs(excess_b), (key, eb, ea, control_eval)
    assert checked >= 1
    if fit.kind == D.TRIP_KIND:
        assert reest  # re-estimated on the evaluation trip, not copied


def test_time_window_segmentation_finds_a_step() -> None:
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 600.0, 0.1)
    r = rng.normal(0.0, 1000.0, t.size)
    r[(t >= 200.0) & (t < 260.0)] += 8000.0
    segs = D.segment_residual(t, r, 1000.0)
    hot = [s for s in segs if s['significant']]
    assert len(hot) == 1
    assert abs(hot[0]['t_start_s'] - 200.0) <= 2.0 and abs(hot[0]['t_end_s'] - 260.0) <= 2.0
    assert hot[0]['mean_residual_w'] == pytest.approx(8000.0, rel=0.05)
    # Pure noise: one segment, not significant.
    segs = D.segment_residual(t, rng.normal(0.0, 1000.0, t.size), 1000.0)
    assert len(segs) == 1 and segs[0]['significant'] == 0.0


def test_centred_derivative_has_no_lag() -> None:
    t = np.arange(0.0, 20.0, 0.1)
    v = 0.5 * 0.8 * t ** 2  # a = 0.8
    restarted = np.zeros(t.size, dtype=bool)
    restarted[0] = True
    value, slope = D.centred_line(t, v, restarted, 11)
    inner = slice(10, -10)
    assert np.allclose(slope[inner], 0.8 * t[inner], atol=1e-6)
    assert np.allclose(value[inner], v[inner], atol=0.05)  # LS line through a parabola


def test_no_motion_and_no_power_are_refused(setup: Setup) -> None:
    trip, _ = generate_trip(setup.route_truth, PlantConfig.baseline(), seed=1)
    settings = FilterSettings()
    trip.velocity_mps = np.zeros_like(trip.velocity_mps)
    with pytest.raises(D.DiagnoseError, match='no motion'):
        D.build_series(trip, settings)
    trip2, _ = generate_trip(setup.route_truth, PlantConfig.baseline(), seed=1)
    trip2.power_t_s = np.empty(0)
    trip2.power_w = np.empty(0)
    with pytest.raises(D.DiagnoseError, match='dc_power'):
        D.build_series(trip2, settings)


def test_efficiency_scales_streaming_equals_vectorised(setup: Setup) -> None:
    model = setup.model.with_changes(drive_efficiency_scale=0.9, regen_efficiency_scale=0.8,
                                     aux_power_w=3000.0)
    trip, _ = generate_trip(setup.route_truth, PlantConfig.baseline(), seed=2)
    est = StreamingEstimator(model=model, route=setup.route)
    stream = [est.on_velocity(t, v)
              for t, v in zip(trip.velocity_t_s, trip.velocity_mps, strict=True)]
    pred = predict_trip(model, trip.velocity_t_s, trip.velocity_mps, 1.22, setup.route)
    # same air density in both: the estimator's standard atmosphere
    pred = predict_trip(model, trip.velocity_t_s, trip.velocity_mps, est.rho_kg_m3,
                        setup.route)
    got = np.array([s.predicted_power_w for s in stream if s is not None])
    assert np.allclose(got, pred.power_w, rtol=1e-9, atol=1e-6)
    base = predict_trip(setup.model.with_changes(aux_power_w=3000.0), trip.velocity_t_s,
                        trip.velocity_mps, est.rho_kg_m3, setup.route).power_w
    drive = (base > 3000.0 + 1.0)
    regen = (base < 3000.0 - 1.0) & (base > -140e3)
    assert np.allclose(pred.power_w[drive] - 3000.0, (base[drive] - 3000.0) / 0.9, rtol=1e-9)
    assert np.allclose(pred.power_w[regen] - 3000.0, (base[regen] - 3000.0) * 0.8, rtol=1e-9)


@pytest.mark.slow
def test_aux_step_is_windowed_and_tracked_causally(setup: Setup,
                                                   control_eval: dict[str, float]) -> None:
    # HVAC 7 kW switching on at t = 200 s (evaluation trip: at 120 s).
    trip, truth = generate_trip(setup.route_truth, PlantConfig.baseline(
        aux_steps=((200.0, 7000.0),)), seed=SEED_LEARN)
    _, diag = _diagnose(setup, trip)
    assert diag.names == ['aux_power']
    fit = diag.effects[0]
    assert fit.parameters['steps'] == 1.0
    first, second = fit.windows
    assert abs(first['t_end_s'] - 200.0) <= 20.0          # the step, dated between stops
    # Per-window values: the plant's idle loss (~0.3 kW) before, + 7 kW after.
    assert first['aux_power_w'] == pytest.approx(300.0, abs=400.0)
    assert second['aux_power_w'] - first['aux_power_w'] == pytest.approx(7000.0, rel=0.1)
    true_mean = float(np.mean(np.where(truth.t_s >= 200.0, 7000.0, 0.0))) + 300.0
    assert fit.parameters['aux_power_w'] == pytest.approx(true_mean, rel=0.15)
    trip2, _ = generate_trip(setup.route_truth, PlantConfig.baseline(
        aux_steps=((120.0, 7000.0),)), seed=SEED_EVAL)
    learned, learned_route = _learned(setup, diag)
    before, after, reest = D.before_after(trip2, setup.params, setup.route, learned,
                                          learned_route, diag, causal=True)
    steps = reest['aux_power_change_times_s']
    assert steps and steps[0] >= 120.0                     # causal: never before the step
    eb, ea = _errors(before), _errors(after)
    excess_b = eb['net'] - control_eval['net']
    assert abs(ea['net'] - control_eval['net']) <= 0.3 * abs(excess_b), (eb, ea)


@pytest.mark.slow
def test_mass_per_stop_to_stop_segment(setup: Setup) -> None:
    loads = (500.0, 2500.0, 4000.0, 3000.0, 1500.0, 2500.0, 1000.0)
    trip, truth = generate_trip(setup.route_truth, PlantConfig.baseline(
        segment_loads_kg=loads), seed=SEED_LEARN)
    series, diag = _diagnose(setup, trip)
    assert diag.names == ['mass']
    fit = diag.effects[0]
    assert fit.parameters['varies_per_segment'] == 1.0
    moving = truth.speed_mps > 0.5
    true_delta = float(np.mean(truth.mass_kg[moving])) - setup.model.mass_kg
    assert fit.parameters['delta_mass_kg'] == pytest.approx(true_delta, rel=0.25)
    # Each window is a stop-to-stop segment with its own value, following the true load.
    got = [w['delta_mass_kg'] for w in fit.windows]
    mid = [0.5 * (w['t_start_s'] + w['t_end_s']) for w in fit.windows]
    want = np.interp(mid, truth.t_s, truth.mass_kg) - setup.model.mass_kg
    assert len(got) >= 6
    assert float(np.corrcoef(got, want)[0, 1]) >= 0.8
    assert float(np.median(np.abs(np.array(got) - want))) <= 800.0


@pytest.mark.parametrize('delay_s', [0.0, 0.08])
def test_sub_sample_power_lag_is_measured_not_named(setup: Setup, delay_s: float) -> None:
    # A pure delay of the measured power below MIN_LAG_S (no sensor time constant here):
    # not a time_shift effect, but measured (the plant's sampling adds ~0.01 s of its own:
    # 0.014 s found for no delay, 0.083 s for 0.08 s) and carried over as
    # estimator.power_lag_s once it is TIMING_MIN_S from the declared 0.
    trip, _ = generate_trip(setup.route_truth, PlantConfig.baseline(
        power_sensor_tau_s=0.0, power_lag_s=delay_s), seed=SEED_LEARN)
    _, diag = _diagnose(setup, trip)
    assert diag.names == ['none']
    lag = diag.timing['power_lag_s']
    assert abs(lag - delay_s) <= 0.02, diag.timing
    learned = D.learned_values(setup.params.values, diag)
    if abs(lag) >= D.TIMING_MIN_S:
        assert learned['estimator.power_lag_s'] == pytest.approx(lag)
    else:
        assert learned['estimator.power_lag_s'] == setup.params.values['estimator.power_lag_s']
    if delay_s:
        assert diag.timing['sse_drop_pct'] > 10.0  # a 0.08 s lag is a fifth of the SSE


def test_carried_over_power_lag_lowers_the_online_mass_bias(setup: Setup) -> None:
    # The power sensor's 0.05 s time constant (the plant's default) read as a late power:
    # the online mass adapter on the evaluation trip, pairing each acceleration with the
    # power measured at the same instant, comes out low (doc/diagnose.md). With the lag the
    # diagnosis measured on the learning trip it comes out closer to the truth.
    trip, _ = generate_trip(setup.route_truth, PlantConfig.baseline(extra_mass_kg=3000.0),
                            seed=SEED_LEARN)
    _, diag = _diagnose(setup, trip)
    assert diag.names == ['mass']
    assert 0.04 <= diag.timing['power_lag_s'] <= 0.08, diag.timing
    trip2, truth2 = generate_trip(setup.route_truth, PlantConfig.baseline(extra_mass_kg=2000.0),
                                  seed=SEED_EVAL)
    true_kg = float(np.mean(truth2.mass_kg))
    errors = {}
    for carried in (True, False):
        learned, learned_route = _learned(setup, diag)
        if not carried:
            learned = learned.with_values({'estimator.power_lag_s': 0.0})
        _, _, reest = D.before_after(trip2, setup.params, setup.route, learned,
                                     learned_route, diag, causal=True)
        errors[carried] = reest['mass_kg'] - true_kg
    # Measured: -94 kg with the power paired at the instant, -44 kg with the 0.058 s lag
    # (with f_r estimated alongside, before the mass tracker went mass-only: -428 / -190 kg).
    assert errors[False] < -50.0  # the bias this removes part of
    assert errors[True] - errors[False] >= 30.0, errors
    assert abs(errors[True]) < abs(errors[False])
    # The mass effect's tracker estimates the mass alone (f_r is another effect's).
    tracker = diag.effects[0].effect.tracker(setup.model, setup.params, diag.noise_w,
                                             diag.effects[0])
    assert tracker is not None and not tracker.adapter.estimate_rolling_resistance

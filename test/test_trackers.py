"""Online trip-effect trackers and LiveEstimator.track_effects (causal, plain arithmetic)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from busenergy_ros.core.adaptation import OnlineAdapter
from busenergy_ros.core.live import LiveEstimator
from busenergy_ros.core.model import VehicleModel
from busenergy_ros.core.settings import Settings, settings_from_values
from busenergy_ros.core.trackers import MassTracker, ScalarTracker, TrackerSample

BASE = {
    'vehicle.mass_kg': 15000.0, 'vehicle.frontal_area_m2': 8.2,
    'vehicle.drag_coefficient': 0.7, 'vehicle.rolling_resistance_coefficient': 0.0085,
    'vehicle.wheel_radius_m': 0.48, 'vehicle.gear_ratio': 6.2,
}


def _params(tmp_path: Path) -> Settings:
    return settings_from_values(BASE, tmp_path)


def _aux_tracker(model: VehicleModel) -> ScalarTracker:
    return ScalarTracker('aux_power', 'aux_power_w', 0.0, 20000.0, 100.0, 1000.0,
                         (0.0, 2e5), lambda v, a, p: v <= 0.0, forgetting=0.9999,
                         detect_steps=True)


def test_aux_tracker_follows_an_on_step_and_dates_it(tmp_path: Path) -> None:
    model = VehicleModel.from_settings(_params(tmp_path))
    tr = _aux_tracker(model)
    rng = np.random.default_rng(1)
    for k in range(3000):   # 300 s at standstill, HVAC 2 kW then 7 kW from t = 150 s
        t = 0.1 * k
        p = (2000.0 if t < 150.0 else 7000.0) + 1000.0 * rng.standard_normal()
        tr.update(model.with_changes(**tr.changes()), TrackerSample(t, 0.0, 0.0, 0.0, 1.2, p))
        if abs(t - 149.9) < 1e-6:
            assert tr.theta == pytest.approx(2000.0, abs=300.0)
    assert tr.theta == pytest.approx(7000.0, abs=300.0)
    steps = tr.change_times_s()
    assert steps and 150.0 <= steps[0] <= 152.0   # detected within 2 s, never before


def _fr_tracker(steady_s: float) -> ScalarTracker:
    return ScalarTracker('rolling_resistance', 'rolling_resistance_coefficient', 0.0085,
                         0.004, 0.0004, 1000.0, (0.0005, 0.05),
                         lambda v, a, p: v > 3.0 and abs(a) < 0.3 and p > 0.0,
                         power_pairing='centre', steady_s=steady_s)


def test_steady_tracker_uses_only_samples_inside_a_steady_stretch(tmp_path: Path) -> None:
    # Cruise at 10 m/s; every 5 s a 1.5 s launch whose first second the filter's (3 s)
    # acceleration still reads as cruise (0) while the power already climbs (by 3 kW, within
    # the outlier gate), and whose last 0.5 s read |a| = 0.6 > 0.3. Every sample used: the
    # estimate sits high; with steady_s = 1 s no sample within 1 s of the out-of-cruise ones
    # is used, each use waits 1 s, and the estimate is the true f_r.
    model = VehicleModel.from_settings(_params(tmp_path))
    true_fr = 0.0100
    plant = model.with_changes(rolling_resistance_coefficient=true_fr)
    means = {}
    for steady in (0.0, 1.0):
        tr = _fr_tracker(steady)
        assert tr.power_pairing == 'centre'
        used_t: list[float] = []
        bad_t: list[float] = []
        history: list[float] = []
        step = tr._step

        def spy(m: VehicleModel, s: TrackerSample, step: object = step,
                used_t: list[float] = used_t) -> None:
            used_t.append(s.t_s)
            step(m, s)  # type: ignore[operator]
        tr._step = spy  # type: ignore[method-assign]
        for k in range(6000):
            t = 0.1 * k
            phase = t % 5.0
            burst = phase >= 3.5
            a = 0.6 if phase >= 4.5 else 0.0
            if a > 0.3:
                bad_t.append(t)
            p = plant.power_scalar(10.0, 0.02 if burst and a == 0.0 else a, 0.0, 1.2)
            tr.update(model.with_changes(**tr.changes()),
                      TrackerSample(t, 10.0, a, 0.0, 1.2, p))
            history.append(tr.theta)
        means[steady] = float(np.mean(history[3000:]))
        if steady:
            bad = np.array(bad_t)
            near = [t for t in used_t if np.min(np.abs(bad - t)) < 1.0 - 1e-9]
            assert used_t and not near  # nothing within 1 s of a sample outside cruise
            assert max(used_t) <= 0.1 * 5999 - 1.0 + 1e-9  # each use waits 1 s
    # Measured: 1.046 x and 1.000 x the true f_r.
    assert means[0.0] > 1.025 * true_fr
    assert means[1.0] == pytest.approx(true_fr, rel=0.005)


def test_scalar_tracker_refuses_an_unknown_pairing() -> None:
    with pytest.raises(ValueError, match='power_pairing'):
        ScalarTracker('x', 'aux_power_w', 0.0, 1.0, 0.1, 1.0, (0.0, 1.0),
                      lambda v, a, p: True, power_pairing='later')


def test_mass_tracker_reopens_only_after_a_stop(tmp_path: Path) -> None:
    model = VehicleModel.from_settings(_params(tmp_path))
    tr = MassTracker(OnlineAdapter(model), door_std_kg=2000.0)
    tr.update(model, TrackerSample(0.0, 5.0, 0.5, 0.0, 1.2, 80000.0))
    for k in range(15):   # 1.5 s standstill: not a stop
        tr.update(model, TrackerSample(1.0 + 0.1 * k, 0.0, 0.0, 0.0, 1.2, 0.0))
    tr.update(model, TrackerSample(3.0, 5.0, 0.5, 0.0, 1.2, 80000.0))
    assert tr.change_times_s() == []
    std0 = tr.adapter.mass_std_kg
    for k in range(40):   # 4 s standstill: doors may open
        tr.update(model, TrackerSample(4.0 + 0.1 * k, 0.0, 0.0, 0.0, 1.2, 0.0))
    tr.update(model, TrackerSample(9.0, 5.0, 0.5, 0.0, 1.2, 80000.0))
    assert tr.change_times_s() == [9.0]
    assert tr.adapter.mass_std_kg > std0


def test_live_aux_tracker_reads_a_noisy_standstill(tmp_path: Path) -> None:
    """A GNSS-like speed reads sigma 0.05 m/s around zero at standstill: half of the samples
    are above zero. The effect's aux tracker in the LiveEstimator still takes the stop (raw
    speed below NOISY_STILL_MAX_MPS, the filtered one at standstill, for 1 s on both
    sides); with the raw-zero rule of before it took none of it once its 1 s rule was on
    (SUMO's HVAC trips: B after = B before, -11 %)."""
    from busenergy_ros.core.diagnose.effects import EFFECTS, Fit
    settings = _params(tmp_path)
    live = LiveEstimator(settings, adaptation=False)
    aux = next(e for e in EFFECTS if e.name == 'aux_power')
    tracker = aux.tracker(live.model, settings, 1000.0, Fit(aux, None, {}))  # type: ignore[arg-type]
    assert tracker is not None
    live.track_effects([tracker])
    rng = np.random.default_rng(9)
    base = live.model.aux_power_w
    for k in range(600):   # 60 s at standstill drawing 5 kW more than declared
        t = 0.1 * k
        live.on_power(t, base + 5000.0 + 1000.0 * rng.standard_normal())
        live.on_velocity(t, round(float(rng.normal(0.0, 0.05)), 2))
    assert live.tracked_changes()['aux_power_w'] == pytest.approx(base + 5000.0, abs=400.0)


def test_live_estimator_predicts_with_tracked_effects(tmp_path: Path) -> None:
    live = LiveEstimator(_params(tmp_path), adaptation=False)
    live.track_effects([_aux_tracker(live.model)])
    res = None
    for k in range(600):   # 60 s at standstill drawing 5 kW
        t = 0.1 * k
        live.on_power(t, 5000.0)
        res = live.on_velocity(t, 0.0)
    assert res is not None
    assert res.predicted_power_w == pytest.approx(5000.0, abs=100.0)
    assert live.tracked_changes()['aux_power_w'] == pytest.approx(5000.0, abs=100.0)
    live.reset('new trip')
    assert live.tracked_changes()['aux_power_w'] == 0.0
    live.track_effects([])
    assert live.estimator.model == live.model


@pytest.mark.parametrize('name, measured', [('mass_const_ce', -0.032), ('mass_const', -0.025)])
def test_causal_mass_tracker_pairs_power_with_the_filters_instant(tmp_path: Path, name: str,
                                                                  measured: float) -> None:
    """Speed and acceleration refer to the filter's window centre; so must the power.

    On the evaluation trip B of a SYNTHETIC mass scenario (+2000 kg on the constant-efficiency
    plant, +1800 kg on the loss-map one, calibration error on), the diagnose mass tracker run
    causally in the LiveEstimator. Measured: the mean of its estimate over the second half of
    the trip is -3.2 % / -2.5 % off the true mass. With the newest power (1.5 s after the
    window centre) it was +5.9 % / -4.1 % (the power of a later instant read as mass), and the
    net energy after diagnose +14.2 % on mass_const_ce. Pinned: within 4 %.
    """
    from busenergy_ros import bagio
    from busenergy_ros.core.params import load_params_file
    from busenergy_ros.core.replay import run_replay
    from busenergy_ros.core.settings import load_settings
    from busenergy_ros.synth.scenarios import SCENARIOS, build
    root = Path(__file__).resolve().parents[1]
    sc = next(s for s in SCENARIOS if s.name == name)
    truth = build(sc, tmp_path, dict(load_params_file(root / 'config' / 'estimator.yaml').values))
    settings = load_settings(tmp_path / 'params.yaml')
    live = LiveEstimator(settings, adaptation=False)
    ad = settings.adaptation
    tracker = MassTracker(OnlineAdapter(live.model, settings.vehicle.max_payload_kg,
                                        ad.forgetting_factor, ad.initial_mass_std_kg),
                          door_std_kg=300.0)
    live.track_effects([tracker])
    estimates: list[tuple[float, float]] = []
    update = tracker.update

    def recording(model: VehicleModel, sample: TrackerSample) -> None:
        update(model, sample)
        estimates.append((sample.t_s, tracker.adapter.mass_kg))

    tracker.update = recording  # type: ignore[method-assign]
    run_replay(bagio.read_trip(str(tmp_path / 'B')), settings, live=live)
    t, m = np.array(estimates).T
    true_mass = settings.vehicle.mass_kg + truth['trips']['B']['values']['delta_mass_kg']
    rel = float(np.mean(m[t > 0.5 * t[-1]]) / true_mass - 1.0)
    assert abs(rel) <= 0.04, (rel, measured)


def test_outlier_gate_follows_the_innovations_spread_not_only_the_sensor_noise(
        tmp_path: Path) -> None:
    # Cruise at 10 m/s with a model misfit much wider than the 1 kW sensor noise the tracker
    # is told about, and skewed (most samples a little low, a few far high: transients that
    # pass as cruise), mean zero. Gated at 5 kW (5 sigma of the sensor alone) the tracker
    # would skip most of the high side and end low; gated on the innovations' own spread it
    # is unbiased. A real outlier (a 300 kW spike, 1 % of the samples) is still skipped.
    model = VehicleModel.from_settings(_params(tmp_path))
    true_fr = 0.0100
    truth = model.with_changes(rolling_resistance_coefficient=true_fr)
    p_true = truth.power_scalar(10.0, 0.0, 0.0, 1.2)
    rng = np.random.default_rng(7)
    n = 6000
    misfit = 6000.0 * (rng.exponential(1.0, n) - 1.0) + 1000.0 * rng.standard_normal(n)
    spikes = rng.random(n) < 0.01
    tr = _fr_tracker(0.0)
    for k in range(n):
        p = p_true + misfit[k] + (300000.0 if spikes[k] else 0.0)
        tr.update(model.with_changes(**tr.changes()), TrackerSample(0.1 * k, 10.0, 0.0, 0.0,
                                                                    1.2, p))
    # Sensitivity at 10 m/s: ~1.6 kW per 0.001 of f_r; the misfit's mean over the last
    # ~2000 effective samples is within ~0.15 kW, so 2 % (0.0002) is 2 sigma or more.
    assert tr.theta == pytest.approx(true_fr, rel=0.02)
    # Without the spikes skipped the estimate would be ~+1.8x off (3 kW of mean shift).
    assert tr.samples < n - 0.8 * int(spikes.sum())


def test_aux_tracker_ignores_the_launch_power_before_the_speed_reads_it(tmp_path: Path) -> None:
    """The motor's torque, and the newest power with it, rises before the speed sensor reads
    the launch: the last 'standstill' samples of every stop carry 30-60 kW. The effect's own
    tracker (AuxPower.tracker) uses a standstill sample only inside 1 s of standstill on
    both sides, so it stays at the 5 kW load; the same tracker without that rule takes the
    launch as an aux step and jumps."""
    from busenergy_ros.core.diagnose.effects import EFFECTS, Fit
    settings = _params(tmp_path)
    model = VehicleModel.from_settings(settings).with_changes(aux_power_w=0.0)
    aux = next(e for e in EFFECTS if e.name == 'aux_power')
    tracker = aux.tracker(model, settings, 1000.0, Fit(aux, None, {}))  # type: ignore[arg-type]
    assert isinstance(tracker, ScalarTracker)
    plain = ScalarTracker('aux_power', 'aux_power_w', 0.0, 20000.0, 100.0, 1000.0,
                          (0.0, 2e5), lambda v, a, p: v <= 0.0, forgetting=0.9999,
                          detect_steps=True)
    rng = np.random.default_rng(4)
    t = 0.0
    for _stop in range(6):
        for k in range(200):   # 20 s at standstill, the last 0.3 s already launching
            p = 5000.0 + 1000.0 * rng.standard_normal() + (45000.0 if k >= 197 else 0.0)
            for tr in (tracker, plain):
                tr.update(model.with_changes(**tr.changes()), TrackerSample(t, 0.0, 0.0, 0.0,
                                                                             1.2, p))
            t += 0.1
        for _k in range(300):  # 30 s moving: no standstill samples
            for tr in (tracker, plain):
                tr.update(model.with_changes(**tr.changes()),
                          TrackerSample(t, 8.0, 0.0, 0.0, 1.2, 40000.0))
            t += 0.1
        assert tracker.theta == pytest.approx(5000.0, abs=400.0)   # through every drive
    assert len(tracker.change_times_s()) <= 1   # no step but, at most, the first load
    # Without the rule every launch reads as a step: the estimate jumps at each one.
    assert len(plain.change_times_s()) >= 5
    assert plain.theta > 8000.0

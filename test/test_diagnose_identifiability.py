"""diagnose identifiability: look-alike effects told apart by their physical signatures.

SYNTHETIC trips from the package's plant (``busenergy_ros.synth``), built like the bench's
scenarios (declared mass, C_d and f_r off by a seeded calibration error in +-1.5 %) but with
other seeds and other magnitudes than ``synth/scenarios.py``, so that the rules are pinned on
trips the bench does not contain:

- a regeneration cap acts only in regenerative braking, a grade on every sample of its
  stretch: a cap is not also named ``road_grade``;
- a drive-efficiency loss scales the traction power in cruise and in acceleration alike (and
  leaves regeneration alone): it is ``efficiency``, not ``mass`` + ``rolling_resistance``;
- at standstill only the aux load acts: with a passenger load on top, ``aux_power`` is named;
- rolling resistance (force constant in speed) and a headwind (growing with speed) are fitted
  jointly (their SSE valley is long and narrow).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from busenergy_ros.core import diagnose as D
from busenergy_ros.core.diagnose.effects import grade_seen_outside_braking
from busenergy_ros.core.diagnose.selection import signature_significant
from busenergy_ros.core.estimator import FilterSettings
from busenergy_ros.core.model import VehicleModel
from busenergy_ros.core.params import load_params_file
from busenergy_ros.core.settings import load_settings
from busenergy_ros.synth.scenarios import Scenario, build

ROOT = Path(__file__).resolve().parents[1]
TOLERANCE = 0.25


def _diagnose(tmp_path: Path, sc: Scenario) -> tuple[D.Series, D.Diagnosis, dict[str, Any]]:
    from busenergy_ros.tools.common import load_diagnose_trip as _load_trip
    base = dict(load_params_file(ROOT / 'config' / 'estimator.yaml').values)
    truth = build(sc, tmp_path / sc.name, base)
    settings = load_settings(tmp_path / sc.name / 'params.yaml')
    route = settings.route.route
    assert route is not None
    series = D.build_series(_load_trip(str(tmp_path / sc.name / 'A')),
                            FilterSettings.from_settings(settings.estimator))
    diag = D.diagnose(series, D.Spec(VehicleModel.from_settings(settings), route),
                      calibration_uncertainty=settings.diagnose.calibration_uncertainty)
    return series, diag, truth['trips']['A']['values']


def _param(diag: D.Diagnosis, key: str) -> float:
    for fit in diag.effects:
        if key in fit.parameters:
            return float(fit.parameters[key])
    raise AssertionError(f'{key} not reported by {diag.names}')


def _close(got: float, want: float) -> bool:
    return abs(got - want) <= TOLERANCE * abs(want)


@pytest.mark.slow
def test_regen_cap_is_not_a_grade(tmp_path: Path) -> None:
    sc = Scenario('t_regen_cap', 'regen cap 80 kW', ('regen_limit',),
                  {'max_regen_power_w': 80e3}, {'max_regen_power_w': 80e3}, seed=41)
    _, diag, truth = _diagnose(tmp_path, sc)
    assert diag.names == ['regen_limit']
    assert _close(_param(diag, 'max_regen_power_w'), truth['max_regen_power_w'])


@pytest.mark.slow
def test_drive_efficiency_loss_is_not_mass_and_rolling(tmp_path: Path) -> None:
    sc = Scenario('t_efficiency', 'drive efficiency x 0.92', ('efficiency',),
                  {'drive_efficiency_scale': 0.92}, {'drive_efficiency_scale': 0.92}, seed=42)
    _, diag, _ = _diagnose(tmp_path, sc)
    assert diag.names == ['efficiency']
    fit = diag.effects[0]
    assert _close(1.0 - fit.parameters['drive_efficiency_scale'], 0.08)
    # Regeneration is untouched: its scale is not freed to follow the noise.
    assert fit.parameters['regen_efficiency_scale'] == pytest.approx(1.0, abs=0.03)


@pytest.mark.slow
def test_aux_load_is_named_under_a_passenger_load(tmp_path: Path) -> None:
    sc = Scenario('t_aux_mass', 'aux 4 kW + 2000 kg', ('aux_power', 'mass'),
                  {'aux_power_w': 4000.0, 'extra_mass_kg': 2000.0},
                  {'aux_power_w': 4000.0, 'extra_mass_kg': 2000.0}, seed=43)
    _, diag, truth = _diagnose(tmp_path, sc)
    assert sorted(diag.names) == ['aux_power', 'mass']
    assert _close(_param(diag, 'aux_power_w'), truth['aux_power_w'])
    assert _close(_param(diag, 'delta_mass_kg'), truth['delta_mass_kg'])


@pytest.mark.slow
def test_rolling_resistance_and_headwind_fitted_jointly(tmp_path: Path) -> None:
    # A force constant in speed and one growing with speed: fitted one after the other the
    # pair stops on the side of a long narrow SSE valley; the joint polish goes down it.
    # (Named as a pair on this short low-speed route they are not: the valley is nearly flat,
    # doc/diagnose.md "What goes wrong".)
    from busenergy_ros.core.diagnose.effects import EFFECTS
    from busenergy_ros.core.diagnose.selection import fit_members
    from busenergy_ros.core.diagnose.spec import sse
    sc = Scenario('t_rolling_wind', 'f_r x 1.3 + headwind 5 m/s',
                  ('rolling_resistance', 'headwind'),
                  {'rolling_resistance_scale': 1.3, 'headwind_mps': 5.0}, seed=44)
    from busenergy_ros.tools.common import load_diagnose_trip as _load_trip
    base_values = dict(load_params_file(ROOT / 'config' / 'estimator.yaml').values)
    build(sc, tmp_path / sc.name, base_values)
    settings = load_settings(tmp_path / sc.name / 'params.yaml')
    assert settings.route.route is not None
    series = D.build_series(_load_trip(str(tmp_path / sc.name / 'A')),
                            FilterSettings.from_settings(settings.estimator))
    base = D.Spec(VehicleModel.from_settings(settings), settings.route.route)
    by = {e.name: e for e in EFFECTS}
    pair = (by['headwind'], by['rolling_resistance'])
    ok = series.ok
    first = pair[0].fit(series, base, ok)
    second = pair[1].fit(series, first.spec, ok)
    again = pair[0].fit(series, pair[0].undo(second.spec, base), ok)
    fits, joint = fit_members(series, base, base, pair, ok)
    assert sse(series, joint, ok) <= sse(series, again.spec, ok)
    assert sse(series, joint, ok) <= sse(series, first.spec, ok)
    # Each member reports its own parameter from the joint model.
    assert fits[0].parameters['headwind_mps'] == pytest.approx(joint.model.headwind_mps)
    assert fits[1].parameters['rolling_resistance_coefficient'] == pytest.approx(
        joint.model.rolling_resistance_coefficient)


def test_standstill_signature_is_significant_only_with_an_offset() -> None:
    rng = np.random.default_rng(5)
    n = 6000
    t = np.arange(n) * 0.1
    where = np.zeros(n, dtype=bool)
    for k in range(10):                      # ten stops of 20 s
        where[k * 600 + 100:k * 600 + 300] = True
    series = D.Series(t, np.zeros(n), np.zeros(n), np.zeros(n), np.ones(n), np.zeros(n),
                      np.full(n, 0.1), np.zeros(n), 11)
    noise = rng.normal(0.0, 1000.0, n)
    assert not signature_significant(series, noise, where)
    # 1 kW at every stop (a small aux load), and 3 kW at half of them (HVAC on, then off).
    assert signature_significant(series, noise + 1000.0, where)
    half = np.where(t < 300.0, 3000.0, 0.0)
    assert signature_significant(series, noise + half, where)


@pytest.mark.slow
def test_grade_stretch_carried_by_braking_alone_is_rejected(tmp_path: Path) -> None:
    sc = Scenario('t_cap_only', 'regen cap 70 kW', ('regen_limit',),
                  {'max_regen_power_w': 70e3}, seed=45)
    series, diag, _ = _diagnose(tmp_path, sc)
    base = diag.base
    p = D.predict(series, base)
    # The braking phase with the largest capped residual: its grade, fitted with braking in,
    # is carried by braking alone.
    braking = (series.a_mps2 < -0.3) & (p < -80e3) & series.ok
    i = int(np.flatnonzero(braking)[0])
    s0, s1 = float(series.s_m[i]) - 30.0, float(series.s_m[i]) + 30.0
    near = (series.s_m > s0 - 300.0) & (series.s_m < s1 + 300.0)
    local = series.subset(near)
    assert not grade_seen_outside_braking(local, base, s0, s1, 0.05)


def test_grade_windows_find_a_hill_over_half_the_route() -> None:
    """The profile's spread is taken without the stretches that stand out: a hill over half
    the route (2.5 % up over 750 m, level, 2.5 % down over 750 m, on a 3 km profile with
    0.002 of bin noise) was most of the spread and hid itself (sigma 0.024, threshold 0.14,
    nothing found); pure noise still gives no window."""
    from busenergy_ros.core.diagnose.grade import grade_windows
    rng = np.random.default_rng(5)
    centres = np.arange(5.0, 3000.0, 10.0)
    info = np.ones_like(centres)
    hill = np.where((centres > 750) & (centres < 1500), 0.025,
                    np.where((centres > 1750) & (centres < 2500), -0.025, 0.0))
    noise = rng.normal(0.0, 0.002, len(centres))
    wins, sigma, thr = grade_windows(centres, hill + noise, info)
    assert wins == [(750.0, 1500.0), (1750.0, 2500.0)]
    assert sigma == pytest.approx(0.002, rel=0.25)
    assert thr == pytest.approx(0.012, rel=0.3)
    wins0, sigma0, _ = grade_windows(centres, noise, info)
    assert wins0 == [] and sigma0 == pytest.approx(0.002, rel=0.25)
    # A single short hill as before: found, and the spread barely moves.
    bump = np.where((centres > 1200) & (centres < 1400), 0.03, 0.0)
    wins1, sigma1, _ = grade_windows(centres, bump + noise, info)
    assert wins1 == [(1200.0, 1400.0)] and sigma1 == pytest.approx(sigma0, rel=0.1)


def test_overlapping_grade_offsets_are_reported_as_the_road_grade_per_piece() -> None:
    """A fit's stretches are offsets whose moved ends may overlap (SUMO's hill with
    passengers: 740-870 m at +2.51 % and 770-840 m at +0.58 %); the report gives the road's
    grade per non-overlapping piece, the same route and elevation change."""
    from busenergy_ros.core.diagnose.grade import grade_pieces, route_with_grades
    from busenergy_ros.core.route import Route
    offsets = [(740.0, 870.0, 0.0251), (770.0, 840.0, 0.0058), (900.0, 1150.0, 0.04),
               (1150.0, 1300.0, 0.04), (1810.0, 2180.0, -0.025), (1900.0, 2000.0, 0.025)]
    pieces = grade_pieces(offsets)
    assert pieces == [(740.0, 770.0, 0.0251), (770.0, 840.0, pytest.approx(0.0309)),
                      (840.0, 870.0, 0.0251), (900.0, 1300.0, 0.04),
                      (1810.0, 1900.0, -0.025), (2000.0, 2180.0, -0.025)]
    assert all(b0 >= a1 for (_, a1, _), (b0, _, _) in zip(pieces, pieces[1:], strict=False))
    s = np.linspace(0.0, 3000.0, 7)
    route = Route(s, np.zeros_like(s), np.full_like(s, 13.9), np.zeros_like(s))
    probe = np.arange(0.0, 3000.0, 5.0)
    np.testing.assert_allclose(route_with_grades(route, pieces).grade_at(probe),
                               route_with_grades(route, offsets).grade_at(probe), atol=1e-12)
    assert sum((b - a) * g for a, b, g in pieces) == pytest.approx(
        sum((b - a) * g for a, b, g in offsets))
    assert grade_pieces([]) == []


def test_merge_intervals() -> None:
    """Stretches kept from an earlier fit are re-fitted whole where they overlap (RoadGrade.
    refit); the suite's IoU merges the same way."""
    from busenergy_ros.core.diagnose.grade import merge_intervals
    assert merge_intervals([(900.0, 1150.0), (740.0, 870.0), (770.0, 880.0),
                            (1150.0, 1300.0), (2000.0, 2000.0)]) == [
        (740.0, 880.0), (900.0, 1300.0)]
    assert merge_intervals([]) == []


# ---- a speed sensor with noise at standstill; a trip effect that is off in part of the trip ----
def _noisy_standstill(trip: Any, sigma: float, seed: int) -> Any:
    """The trip with the speed reading noise around zero where the bus stands (GNSS speed),
    quantised to 0.01 m/s as the generator's sensor: the generator's wheel-speed sensor reads
    exactly 0 there."""
    rng = np.random.default_rng(seed)
    v = np.array(trip.velocity_mps, dtype=np.float64)
    still = v <= 0.0
    v[still] = np.round(rng.normal(0.0, sigma, int(still.sum())) / 0.01) * 0.01
    return dataclasses.replace(trip, velocity_mps=v)


def _series_of(tmp_path: Path, sc: Scenario, noisy: bool) -> tuple[D.Series, D.Spec, Any]:
    from busenergy_ros.tools.common import load_diagnose_trip as _load_trip
    base = dict(load_params_file(ROOT / 'config' / 'estimator.yaml').values)
    truth = build(sc, tmp_path / sc.name, base)
    settings = load_settings(tmp_path / sc.name / 'params.yaml')
    trip = _load_trip(str(tmp_path / sc.name / 'A'))
    if noisy:
        trip = _noisy_standstill(trip, 0.05, sc.seed)
    series = D.build_series(trip, FilterSettings.from_settings(settings.estimator))
    assert settings.route.route is not None
    return series, D.Spec(VehicleModel.from_settings(settings), settings.route.route), truth


def test_stops_are_found_when_the_speed_reads_noise_at_standstill(tmp_path: Path) -> None:
    # Runs of raw zeros of 2 s were the only standstills: with sigma 0.05 m/s around zero
    # (SYNTHETIC SUMO trips) no stop was found, so neither the aux signature nor the mass
    # change points existed. The same trip with a clean and a noisy standstill: the same stops.
    sc = Scenario('t_still', 'control', ('none',), {}, {}, seed=71)
    clean, _, _ = _series_of(tmp_path, sc, noisy=False)
    noisy, _, _ = _series_of(tmp_path, sc, noisy=True)
    assert len(clean.stops) >= 10
    assert len(noisy.stops) == len(clean.stops)
    # Each stop loses about 0.7 s at its edges, where the centred line reaches over the
    # braking or the start (measured: 96.5 % of the clean standstill samples kept).
    both = clean.standstill_mask() & noisy.standstill_mask()
    assert both.sum() >= 0.95 * clean.standstill_mask().sum()
    assert noisy.standstill_mask().sum() <= 1.03 * clean.standstill_mask().sum()


@pytest.mark.slow
def test_hvac_switched_on_late_is_named_with_its_step(tmp_path: Path) -> None:
    # +6 kW from 60 % of the trip on, speed noise at standstill. Without stops found the aux
    # was validated on contiguous time folds, those before the step could not improve, and it
    # failed the 4-of-5-folds rule (named `none`, as on SUMO's trips); with the stops, its
    # folds hold a block of every stop-to-stop segment.
    probe = Scenario('t_probe', 'control', ('none',), {}, {}, seed=72)
    series0, _, _ = _series_of(tmp_path, probe, noisy=False)
    t_on = 0.6 * float(series0.t_s[-1])
    sc = Scenario('t_hvac_late', 'HVAC +6 kW late', ('aux_power',),
                  {'aux_steps': ((t_on, 6000.0),)}, {'aux_steps': ((t_on, 6000.0),)}, seed=72)
    series, spec, _ = _series_of(tmp_path, sc, noisy=True)
    diag = D.diagnose(series, spec)
    assert diag.names == ['aux_power']
    fit = diag.effects[0]
    assert len(fit.windows) == 2
    late = fit.windows[1]
    assert abs(late['t_start_s'] - t_on) <= 30.0
    assert _close(late['aux_power_w'] - fit.windows[0]['aux_power_w'], 6000.0)


@pytest.mark.slow
def test_small_aux_load_is_named_by_its_standstill_signature_under_driving_misfit(
        tmp_path: Path) -> None:
    # +1.6 kW, with 15 kW of extra power noise while moving (as the misfit of SUMO's Krauss
    # driver, power RMSE 18 kW): the aux takes half the standstill SSE but about 1 % of the
    # trip's, under the 3 % CV rule; the blocked CV on its own signature names it.
    sc = Scenario('t_aux_small', 'aux +1.6 kW', ('aux_power',), {'aux_power_w': 1600.0},
                  {'aux_power_w': 1600.0}, seed=73)
    series, spec, truth = _series_of(tmp_path, sc, noisy=True)
    rng = np.random.default_rng(73)
    moving = series.v_mps > 0.5
    series.meas_w = series.meas_w + np.where(moving, rng.normal(0.0, 15e3, len(moving)), 0.0)
    diag = D.diagnose(series, spec)
    assert diag.names == ['aux_power']
    cand = [c for c in diag.candidates if c['name'] == 'aux_power'][0]
    assert cand['evidence']['cv_sse_drop_pct'] < 3.0
    assert cand['evidence']['signature_cv_sse_drop_pct'] >= 20.0
    assert _close(_param(diag, 'aux_power_w') - spec.model.aux_power_w, 1600.0)


def test_grade_windows_keep_a_hill_whole_across_its_stops_and_dips() -> None:
    """Hysteresis: a 3 % climb over 800 m with a stop in it (bins without samples) and a 2 %
    descent whose profile hovers around the 6-sigma threshold are one stretch each (they came
    out as two and four fragments: with at most six stretches fitted, the descent never was);
    a 30 m bump at 3 sigma next to flat road stays out."""
    from busenergy_ros.core.diagnose.grade import grade_windows
    rng = np.random.default_rng(8)
    centres = np.arange(5.0, 11000.0, 10.0)
    info = np.ones_like(centres)
    truth = np.where((centres > 1500) & (centres < 2300), 0.03,
                     np.where((centres > 8200) & (centres < 8900), -0.019, 0.0))
    g = truth + rng.normal(0.0, 0.003, len(centres))
    info[(centres > 1890) & (centres < 1900)] = 0.0   # a stop on the climb
    info[(centres > 2060) & (centres < 2090)] = 0.0   # a red light
    g[(centres > 5000) & (centres < 5030)] += 0.012   # a short 4-sigma bump
    wins, sigma, thr = grade_windows(centres, g, info)
    assert sigma == pytest.approx(0.003, rel=0.2)
    climb = [w for w in wins if w[0] < 2300 and w[1] > 1500]
    descent = [w for w in wins if w[0] < 8900 and w[1] > 8200]
    assert len(climb) == 1 and abs(climb[0][0] - 1500) <= 30 and abs(climb[0][1] - 2300) <= 30
    assert len(descent) == 1 and abs(descent[0][0] - 8200) <= 60
    assert abs(descent[0][1] - 8900) <= 60
    assert not [w for w in wins if w[0] < 5030 and w[1] > 5000]


@pytest.mark.slow
def test_hill_with_passengers_is_named_grade_and_mass(tmp_path: Path) -> None:
    """A 2.5 % hill up and down that the declared route lacks, with 0.5-4 t of passengers
    per stop-to-stop segment (heavier on the climb). Fitted one after the other, the heavy
    segments of the climb were read as a steeper climb (3.5 % found in pieces) and a third
    effect, `efficiency`, made up the rest; alternated to the joint fit (`alternate`), the
    grade and the masses come out."""
    hills = ((750.0, 1500.0, 0.025), (1750.0, 2500.0, -0.025))
    sc = Scenario('t_hill_passengers', 'hill + load per segment', ('road_grade', 'mass'),
                  {'hidden_grades': hills,
                   'segment_loads_kg': (500.0, 2500.0, 4000.0, 3000.0, 1500.0, 2500.0, 1000.0)},
                  {}, grades=hills, seed=41)
    _, diag, truth = _diagnose(tmp_path, sc)
    assert sorted(diag.names) == ['mass', 'road_grade']
    grade = next(f for f in diag.effects if f.effect.name == 'road_grade')
    up = [w for w in grade.windows if w['grade'] > 0]
    down = [w for w in grade.windows if w['grade'] < 0]
    assert len(up) == 1 and len(down) == 1
    assert up[0]['s_start_m'] == pytest.approx(750.0, abs=40.0)
    assert up[0]['s_end_m'] == pytest.approx(1500.0, abs=40.0)
    assert up[0]['grade'] == pytest.approx(0.025, abs=0.003)
    assert down[0]['grade'] == pytest.approx(-0.025, abs=0.003)
    assert _close(_param(diag, 'delta_mass_kg'), truth['delta_mass_kg'])

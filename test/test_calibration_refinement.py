"""diagnose refines the declared mass unless an effect owns it (SYNTHETIC scenario suite).

The scenarios' declared mass, C_d and f_r are off by a seeded draw within +-1.5 %, as after a
real calibration. Calibration error is never named; after the selection the declared mass (C_d
and f_r are not refined: doc/diagnose.md) is refined on the diagnosed model within
``diagnose.calibration_uncertainty`` and carried into the learned parameters
(``diagnose.refine_calibration``).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml

from busenergy_ros.core.params import load_params_file
from busenergy_ros.synth import scenarios as S
from busenergy_ros.tools.diagnose import main as diagnose_main

ROOT = Path(__file__).resolve().parents[1]
KEYS = ('vehicle.mass_kg', 'vehicle.drag_coefficient', 'vehicle.rolling_resistance_coefficient')


def _scenario(name: str, d: Path) -> dict[str, Any]:
    base = dict(load_params_file(ROOT / 'config' / 'estimator.yaml').values)
    return S.build(S.by_name(name), d, base)


def _with_refinement(d: Path, on: bool) -> Path:
    doc = yaml.safe_load((d / 'params.yaml').read_text())
    doc['estimator']['ros__parameters'].setdefault('diagnose', {})['refine_calibration'] = on
    out = d / f'params_{"on" if on else "off"}.yaml'
    out.write_text(yaml.safe_dump(doc))
    return out


def _diagnose(d: Path, params: Path, tag: str) -> tuple[dict[str, Any], dict[str, Any]]:
    rep = d / f'report_{tag}.json'
    learned = d / f'learned_{tag}'
    assert diagnose_main([str(d / 'A'), '--params', str(params), '--report', str(rep),
                          '--evaluate', str(d / 'B'), '--learned', str(learned),
                          '--quiet']) == 0
    return json.loads(rep.read_text()), dict(load_params_file(learned / 'params.yaml').values)


@pytest.fixture(scope='module')
def headwind(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    d = tmp_path_factory.mktemp('headwind')
    truth = _scenario('headwind', d)
    declared = dict(load_params_file(d / 'params.yaml').values)
    on = _diagnose(d, _with_refinement(d, True), 'on')
    off = _diagnose(d, _with_refinement(d, False), 'off')
    return {'truth': truth, 'declared': declared, 'on': on, 'off': off}


def test_refinement_is_bounded_and_carried_into_the_learned_parameters(
        headwind: dict[str, Any]) -> None:
    report, learned = headwind['on']
    declared = headwind['declared']
    assert [e['name'] for e in report['effects']] == ['headwind']   # nothing else named
    refined = report['calibration']['refined_relative_change']
    # Headwind owns no calibrated field: the mass is refined, within +-1.5 %; C_d and f_r
    # are kept as declared.
    assert set(refined) == {'mass_kg'}
    rel = refined['mass_kg']
    assert abs(rel) <= 0.015 + 1e-12
    assert learned['vehicle.mass_kg'] == pytest.approx(declared['vehicle.mass_kg'] * (1.0 + rel),
                                                       rel=1e-9)
    for key in ('vehicle.drag_coefficient', 'vehicle.rolling_resistance_coefficient'):
        assert learned[key] == declared[key]
    # The declared mass is 1.4 % light here (seeded calibration draw); the trip says so.
    assert headwind['truth']['calibration_errors']['mass'] < -0.01
    assert rel > 0.005


def test_refinement_brings_the_evaluation_trip_within_2_percent(
        headwind: dict[str, Any]) -> None:
    # Measured (25 Dec 2026): without the refinement B after the loop is -2.57 % net,
    # -2.49 % regenerated (the declared mass stays 1.4 % light); with it -1.88 / -1.56 %.
    on = headwind['on'][0]['after']['energy']
    off = headwind['off'][0]['after']['energy']
    assert headwind['off'][0]['calibration']['refined_relative_change'] == {}
    assert abs(on['net_error_pct']) <= 2.0 and abs(on['regenerated_error_pct']) <= 2.0
    assert abs(on['net_error_pct']) < abs(off['net_error_pct']) - 0.4
    assert abs(off['net_error_pct']) > 2.0
    # Same selection and parameters either way: the refinement comes after it.
    p_on = headwind['on'][0]['effects'][0]['parameters']
    p_off = headwind['off'][0]['effects'][0]['parameters']
    assert p_on == p_off
    # With it off the learned vehicle is the declared one.
    for key in KEYS:
        assert headwind['off'][1][key] == headwind['declared'][key]


@pytest.mark.parametrize('name, effect', [
    ('mass_const', 'mass'),   # the effect owns the mass: its value is the effect's trip mean
    # f_r m g: with f_r fitted, the mass is not identified apart from it on cruise (on SUMO's
    # loss-map plant the refinement took -1.0 % for a mass declared right, doc/diagnose.md)
    ('rolling_resistance', 'rolling_resistance'),
])
def test_a_mass_an_effect_owns_or_absorbs_is_not_refined(tmp_path: Path, name: str,
                                                         effect: str) -> None:
    _scenario(name, tmp_path)
    report, learned = _diagnose(tmp_path, tmp_path / 'params.yaml', 'on')
    assert [e['name'] for e in report['effects']] == [effect]
    assert report['calibration']['refined_relative_change'] == {}
    declared = dict(load_params_file(tmp_path / 'params.yaml').values)
    # the learned mass is the effect's or the declared one, never a refinement of it
    mass = report['learned_parameters'].get('vehicle.mass_kg', declared['vehicle.mass_kg'])
    assert (effect == 'mass') == ('vehicle.mass_kg' in report['learned_parameters'])
    assert learned['vehicle.mass_kg'] == pytest.approx(mass, rel=1e-9)
    kept = ['vehicle.drag_coefficient'] + ([] if effect == 'rolling_resistance'
                                           else ['vehicle.rolling_resistance_coefficient'])
    for key in kept:   # C_d, and f_r unless the effect fitted it, as declared
        assert learned[key] == declared[key]

"""Typed settings (core/settings.py) against the one parameter table (core/params.py)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from busenergy_ros.core.estimator import FilterSettings, StreamingEstimator
from busenergy_ros.core.live import LiveEstimator
from busenergy_ros.core.model import VehicleModel
from busenergy_ros.core.params import PARAMS, PARAMS_BY_NAME, ParamError, load_params_file
from busenergy_ros.core.settings import (FIELD_OF, SECTIONS, Settings, load_settings,
                                         settings_from_values)

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config' / 'estimator.yaml'
#: Fields that hold what the loader read from the files the parameters name.
LOADED = {('powertrain', 'loss_map'), ('powertrain', 'loss_map_path'), ('route', 'route'),
          ('route', 'route_path')}


def test_every_table_entry_is_exactly_one_field_and_back() -> None:
    names = [spec.name for spec in PARAMS]
    assert sorted(FIELD_OF) == sorted(names)
    seen: list[str] = []
    for section, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            param = f.metadata.get('param')
            if param is None:
                assert (section, f.name) in LOADED, f'{section}.{f.name}: no table entry'
                continue
            seen.append(param)
            spec = PARAMS_BY_NAME[param]
            if spec.required:
                assert f.default is dataclasses.MISSING, param
            else:
                assert f.default == spec.default, param
    assert sorted(seen) == sorted(names)  # each entry once
    assert set(SECTIONS) == {f.name for f in dataclasses.fields(Settings)} - {'base_dir', 'path'}


def test_the_sections_are_frozen() -> None:
    s = load_settings(CONFIG)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.vehicle.mass_kg = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.vehicle = s.vehicle  # type: ignore[misc]


def test_load_settings_reads_the_files_once_and_keeps_the_values() -> None:
    pf = load_params_file(CONFIG)
    s = load_settings(CONFIG)
    assert s.values == pf.values
    assert s.vehicle.mass_kg == pf['vehicle.mass_kg']
    assert s.estimator.filter_window_samples == pf['estimator.filter_window_samples']
    assert s.powertrain.loss_map_path == pf.resolve('powertrain.loss_map_file')
    assert (s.powertrain.loss_map is not None) == bool(pf['powertrain.loss_map_file'])
    assert s.route.route_path == pf.resolve('route_file')
    assert s.route.route is not None and s.route.route.length_m > 0.0
    # The typed constructors take every value from the file, and the loaded map as it is.
    model = VehicleModel.from_settings(s)
    assert model.loss_map is s.powertrain.loss_map
    for attr, name in (('mass_kg', 'vehicle.mass_kg'), ('gear_ratio', 'vehicle.gear_ratio'),
                       ('drag_coefficient', 'vehicle.drag_coefficient'),
                       ('max_regen_power_w', 'powertrain.max_regen_power_w'),
                       ('aux_power_w', 'powertrain.aux_power_w'),
                       ('headwind_mps', 'environment.headwind_mps'),
                       ('regen_efficiency_scale', 'powertrain.regen_efficiency_scale')):
        assert getattr(model, attr) == pf[name], name
    fs = FilterSettings.from_settings(s.estimator)
    assert (fs.window_samples, fs.filter_window_samples, fs.polynomial_order, fs.max_gap_s) == (
        pf['estimator.derivative_window_samples'], pf['estimator.filter_window_samples'],
        pf['estimator.filter_polynomial_order'], pf['estimator.max_gap_s'])
    est = StreamingEstimator.from_settings(s)
    assert est.route is s.route.route  # no second read


def test_route_override_and_no_route(tmp_path: Path) -> None:
    pf = load_params_file(CONFIG)
    route_csv = pf.resolve('route_file')
    assert route_csv is not None
    s = load_settings(pf, route_override=route_csv)
    assert s.route.route_path == Path(route_csv)
    s0 = load_settings(pf, load_route=False)
    assert s0.route.route is None and s0.route.route_path is None
    assert LiveEstimator(s0).route is None


def test_with_values_is_a_checked_replace() -> None:
    s = load_settings(CONFIG)
    s2 = s.with_values({'powertrain.aux_power_w': 1500.0})
    assert s2.powertrain.aux_power_w == 1500.0
    assert s.powertrain.aux_power_w != 1500.0  # the old one is unchanged
    assert s2.powertrain.loss_map is s.powertrain.loss_map  # loaded objects are kept
    assert s2.route.route is s.route.route
    assert s2.vehicle is s.vehicle  # untouched sections are shared
    with pytest.raises(ParamError, match='powertrain.aux_power_w'):
        s.with_values({'powertrain.aux_power_w': -1.0})
    with pytest.raises(ParamError, match='vehicle.mass'):
        s.with_values({'vehicle.mass': 1.0})


def test_settings_from_values_refuses_like_the_table() -> None:
    values = dict(load_params_file(CONFIG).values)
    del values['vehicle.mass_kg']
    with pytest.raises(ParamError, match='vehicle.mass_kg: required'):
        settings_from_values(values, CONFIG.parent)


def test_live_estimator_takes_settings_without_io(monkeypatch: pytest.MonkeyPatch) -> None:
    """Given Settings, the core reads no file: the loaders are not called again."""
    s = load_settings(CONFIG)
    from busenergy_ros.core import powertrain, route

    def boom(*_: object, **__: object) -> None:
        raise AssertionError('the core read a file')

    monkeypatch.setattr(powertrain.LossMap, 'from_csv', classmethod(boom))
    monkeypatch.setattr(route.Route, 'from_csv', classmethod(boom))
    live = LiveEstimator(s)
    assert live.route is s.route.route
    assert live.model.loss_map is s.powertrain.loss_map
    assert live.adapter.forgetting_factor == s.adaptation.forgetting_factor

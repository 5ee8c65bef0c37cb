"""Parameter table, YAML loader and the validation rules (the same for node and tools)."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from busenergy_ros.core.params import (PARAMS, PARAMS_BY_NAME, ParamError, load_params_file,
                                       params_to_yaml, validate_params)

ROOT = Path(__file__).resolve().parents[1]
BUNDLED = ROOT / 'config' / 'estimator.yaml'


def _write(tmp_path: Path, body: str) -> Path:
    path = tmp_path / 'p.yaml'
    path.write_text(body)
    return path


MINIMAL = """estimator:
  ros__parameters:
    vehicle:
      mass_kg: 15000.0
      frontal_area_m2: 8.2
      drag_coefficient: 0.7
      rolling_resistance_coefficient: 0.008
      wheel_radius_m: 0.48
      gear_ratio: 6.2
"""


def test_bundled_file_loads_and_resolves_relative_paths() -> None:
    params = load_params_file(BUNDLED)
    assert params['vehicle.mass_kg'] == 15000.0
    assert params.resolve('route_file') == ROOT / 'config' / 'reference_route.csv'
    assert params.resolve('powertrain.loss_map_file') == ROOT / 'config' / 'loss_map.csv'


def test_defaults_filled_in(tmp_path: Path) -> None:
    params = load_params_file(_write(tmp_path, MINIMAL))
    assert params['vehicle.rotating_mass_factor'] == 1.02
    assert params['powertrain.aux_power_w'] == 0.0
    assert params['route_file'] == ''
    assert params.resolve('route_file') is None


def test_integer_for_double_is_refused_with_its_name(tmp_path: Path) -> None:
    # Pinned rule: like ROS 2 Jazzy, a double refuses an integer literal.
    with pytest.raises(ParamError, match=r'vehicle\.mass_kg: .*integer 15000'):
        load_params_file(_write(tmp_path, MINIMAL.replace('15000.0', '15000')))


@pytest.mark.parametrize(('old', 'new', 'pattern'), [
    ('gear_ratio: 6.2', 'gear_ratio: 6.2\n      mass: 1.0', r'vehicle\.mass: unknown'),
    ('      gear_ratio: 6.2\n', '', r'vehicle\.gear_ratio: required'),
    ('0.48', '-0.48', r'vehicle\.wheel_radius_m: .*outside the allowed range'),
    ('0.7', "'fast'", r'vehicle\.drag_coefficient: expected a floating-point'),
    ('0.7', '.nan', r'vehicle\.drag_coefficient: must be finite'),
])
def test_bad_parameters_are_named(tmp_path: Path, old: str, new: str, pattern: str) -> None:
    with pytest.raises(ParamError, match=pattern):
        load_params_file(_write(tmp_path, MINIMAL.replace(old, new, 1)))


def test_file_level_errors(tmp_path: Path) -> None:
    with pytest.raises(ParamError, match='cannot read'):
        load_params_file(tmp_path / 'missing.yaml')
    with pytest.raises(ParamError, match='not valid YAML'):
        load_params_file(_write(tmp_path, 'estimator: [unclosed'))
    with pytest.raises(ParamError, match='no "estimator: ros__parameters:"'):
        load_params_file(_write(tmp_path, 'other_node:\n  ros__parameters: {}\n'))


def test_wildcard_section_and_dotted_keys(tmp_path: Path) -> None:
    body = MINIMAL.replace('estimator:', '/**:') + "    powertrain.aux_power_w: 5000.0\n"
    assert load_params_file(_write(tmp_path, body))['powertrain.aux_power_w'] == 5000.0


def test_int_and_bool_types() -> None:
    base = validate_params(load_params_file(BUNDLED).values)
    with pytest.raises(ParamError, match='derivative_window_samples: expected an integer'):
        validate_params({**base, 'estimator.derivative_window_samples': 11.0})


def test_yaml_round_trip(tmp_path: Path) -> None:
    params = load_params_file(BUNDLED)
    text = params_to_yaml(params.values, comments='generated')
    assert text.startswith('# generated\n')
    again = load_params_file(_write(tmp_path, text))
    assert again.values == params.values


def test_table_is_complete_and_consistent() -> None:
    assert len(PARAMS_BY_NAME) == len(PARAMS)
    for spec in PARAMS:
        assert spec.description, spec.name
        assert spec.ptype in ('double', 'int', 'bool', 'string'), spec.name
        if spec.default is not None and spec.ptype in ('double', 'int'):
            assert spec.min <= spec.default <= spec.max, spec.name
    contract = ['vehicle.mass_kg', 'vehicle.rotating_mass_factor', 'vehicle.frontal_area_m2',
                'vehicle.drag_coefficient', 'vehicle.rolling_resistance_coefficient',
                'vehicle.wheel_radius_m', 'vehicle.gear_ratio', 'powertrain.loss_map_file',
                'powertrain.drive_efficiency', 'powertrain.regen_efficiency',
                'powertrain.max_regen_power_w', 'powertrain.regen_min_speed_mps',
                'powertrain.aux_power_w', 'route_file']
    assert set(contract) <= set(PARAMS_BY_NAME)
    assert PARAMS_BY_NAME['vehicle.rotating_mass_factor'].default == 1.02
    assert PARAMS_BY_NAME['powertrain.aux_power_w'].default == 0.0


def test_readme_parameter_table_agrees_with_the_code() -> None:
    readme = (ROOT / 'README.md').read_text(encoding='utf-8')
    rows = {m.group(1): m.group(0) for m in re.finditer(r'^\| `([a-z0-9_.]+)` \|.*$', readme,
                                                         re.MULTILINE)}
    for spec in PARAMS:
        assert spec.name in rows, f'{spec.name} missing from the README parameters table'
        row = rows[spec.name]
        assert f'| {spec.ptype} |' in row, spec.name
        shown = 'required' if spec.required else repr(spec.default).strip("'")
        if isinstance(spec.default, bool):
            shown = str(spec.default).lower()
        assert f'| {shown or "(empty)"} |' in row.replace('`', ''), (spec.name, row)

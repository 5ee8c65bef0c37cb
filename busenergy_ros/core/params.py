"""The parameter table: one record per parameter, shared by the node, the tools and the README.

A parameters file is a ROS 2 parameters YAML (``estimator: ros__parameters: ...``, nested or
dotted keys). The same file works for ``ros2 run busenergy_ros estimator --ros-args
--params-file F`` and for the command-line tools, because both check it against :data:`PARAMS`.

Typing rule (pinned in ``test/test_params.py``): like ROS 2 Jazzy, a ``double`` parameter refuses
an integer literal (write ``12000.0``, not ``12000``) so that a file accepted by the tools is also
accepted by the node; an ``int`` parameter refuses a float. Unknown names are refused (Jazzy
would silently ignore them, hiding typos such as ``vehicle.mass``).
"""
from __future__ import annotations

import math
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from collections.abc import Mapping

import yaml

NODE_NAME = 'estimator'


class ParamError(ValueError):
    """A parameter is unknown, missing, wrongly typed or out of range; the message names it."""


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name (dotted), type, default, unit, range and meaning.

    ``ptype`` is one of ``'double'``, ``'int'``, ``'bool'``, ``'string'``. ``default`` is
    ``None`` for a required parameter. ``read_only`` parameters cannot change while the node runs
    (the node refuses a change with the reason); the others are applied at run time. A string
    parameter with ``choices`` takes one of them only.
    """

    name: str
    ptype: str
    default: Any
    unit: str
    min: float | None
    max: float | None
    description: str
    read_only: bool = True
    choices: tuple[str, ...] = ()

    @property
    def required(self) -> bool:
        """True when the parameter has no default and must be given."""
        return self.default is None


def _d(name: str, default: float | None, unit: str, lo: float, hi: float, text: str,
       read_only: bool = True) -> ParamSpec:
    return ParamSpec(name, 'double', default, unit, lo, hi, text, read_only)


PARAMS: tuple[ParamSpec, ...] = (
    # --- identity and inputs of the node ---
    ParamSpec('vehicle_id', 'string', '', '', None, None,
              'Vehicle identity: the hardware_id of every /diagnostics status; empty = the '
              "node's fully qualified name (e.g. /bus_17/estimator).", read_only=False),
    ParamSpec('inputs.velocity_type', 'string', 'twist_stamped', '', None, None,
              'Message type of the velocity topic: twist_stamped (geometry_msgs/TwistStamped, '
              'twist.linear.x) or odometry (nav_msgs/Odometry, twist.twist.linear.x in the '
              'body frame, e.g. robot_localization); the sample time is header.stamp.',
              choices=('twist_stamped', 'odometry')),
    ParamSpec('inputs.dc_power_source', 'string', 'float64', '', None, None,
              'Where the measured DC power comes from: float64 (powertrain/dc_power, '
              'std_msgs/Float64, timed on receipt) or battery_state (the battery topic, '
              '-voltage x current of sensor_msgs/BatteryState, timed by header.stamp).',
              choices=('float64', 'battery_state')),
    # --- vehicle (CONTRACT section 3) ---
    _d('vehicle.mass_kg', None, 'kg', 1000.0, 60000.0,
       'Vehicle mass m as declared (curb + driver + nominal load); online adaptation refines it.'),
    _d('vehicle.rotating_mass_factor', 1.02, '-', 1.0, 1.5,
       'm_eff / m: rotating inertia of wheels and driveline as extra mass (paper eq. 1: 1.02).'),
    _d('vehicle.frontal_area_m2', None, 'm^2', 0.5, 20.0, 'Frontal area A_f.'),
    _d('vehicle.drag_coefficient', None, '-', 0.05, 2.0,
       'Aerodynamic drag coefficient C_d (from coastdown: fit_coastdown).'),
    _d('vehicle.rolling_resistance_coefficient', None, '-', 0.0005, 0.05,
       'Rolling resistance coefficient f_r (from coastdown: fit_coastdown).'),
    _d('vehicle.wheel_radius_m', None, 'm', 0.1, 1.5,
       'Dynamic rolling radius of the driven wheels.'),
    _d('vehicle.gear_ratio', None, '-', 0.5, 50.0,
       'Total reduction between motor and wheel (motor turns per wheel turn).'),
    _d('vehicle.max_payload_kg', 6000.0, 'kg', 0.0, 40000.0,
       'Largest passenger load above the declared mass; bounds the online mass estimate.'),
    # --- powertrain ---
    ParamSpec('powertrain.loss_map_file', 'string', '', '', None, None,
              'Loss-map CSV (motor_speed_rad_s,motor_torque_nm,loss_w); empty: use the two '
              'constant efficiencies. Relative to the parameters file.'),
    _d('powertrain.drive_efficiency', 0.90, '-', 0.3, 1.0,
       'Battery-to-wheel efficiency when driving (constant-efficiency mode only).'),
    _d('powertrain.regen_efficiency', 0.85, '-', 0.0, 1.0,
       'Wheel-to-battery efficiency when regenerating (constant-efficiency mode only).'),
    _d('powertrain.max_regen_power_w', 150000.0, 'W', 0.0, 2.0e6,
       'Cap on the net power into the battery as dc_power measures it (after aux_power_w); '
       'the friction brakes take the rest.'),
    _d('powertrain.regen_min_speed_mps', 1.5, 'm/s', 0.0, 15.0,
       'Below this speed nothing is regenerated (hard cut; friction brakes stop the bus).'),
    _d('powertrain.regen_fade_speed_mps', 0.0, 'm/s', 0.0, 15.0,
       'Below this speed the regenerating torque limit fades linearly to zero at '
       'regen_min_speed_mps (a drive controller\'s low-speed regeneration fade; the friction '
       'brakes take the rest); 0 or at most regen_min_speed_mps: the hard cut alone.'),
    _d('powertrain.aux_power_w', 0.0, 'W', 0.0, 2.0e5,
       'Constant auxiliary load on the same DC link, included in the measured dc_power.',
       read_only=False),
    _d('powertrain.max_motor_torque_nm', 2500.0, 'N m', 1.0, 1.0e5,
       'Peak motor torque (torque-limit curve: min(T_max, P_max / omega)).'),
    _d('powertrain.max_motor_power_w', 250000.0, 'W', 1.0, 5.0e6,
       'Peak motor shaft power (torque-limit curve).'),
    # --- environment ---
    _d('environment.headwind_mps', 0.0, 'm/s', -30.0, 30.0,
       'Mean wind component against the bus (positive = headwind) in the drag term.'),
    _d('environment.gravity_mps2', 9.81, 'm/s^2', 9.7, 9.9, 'Gravitational acceleration g.'),
    # --- route ---
    ParamSpec('route_file', 'string', '', '', None, None,
              'Route CSV (s_m,elevation_m,speed_limit_mps,stop_dwell_s); empty: no route, no '
              'energy_to_go. Relative to the parameters file.', read_only=False),
    _d('route.grade_smoothing_m', 40.0, 'm', 0.0, 1000.0,
       'Width of the moving-average window applied to the route elevation before the grade '
       'is taken (suppresses height-map steps).'),
    # --- estimator (streaming state) ---
    ParamSpec('estimator.derivative_window_samples', 'int', 11, 'samples', 2, 200,
              'Window of the centred (zero-lag, offline) least-squares line through which '
              'diagnose fits its effects (11 = 1.0 s at 10 Hz); the live filter is '
              'estimator.filter_window_samples.'),
    ParamSpec('estimator.filter_window_samples', 'int', 27, 'samples', 2, 200,
              'Speed/acceleration filter window N: speed and acceleration are the value of a '
              'local quadratic and the slope of a local polynomial (Savitzky-Golay) through the '
              'last N accepted speed samples, both at the window centre, (N - 1)/2 samples '
              'before the newest (27: 1.3 s at 10 Hz); each prediction carries that time.'),
    ParamSpec('estimator.filter_polynomial_order', 'int', 5, '-', 1, 9,
              'Order of the local polynomial whose slope at the window centre is the '
              'acceleration (1 = least-squares line); capped at the samples in the window - 1.'),
    _d('estimator.speed_noise_mps', 0.03, 'm/s', 0.0, 2.0,
       'Prior standard deviation of the speed sensor noise (quantisation included); the '
       'estimate from the data (third differences while moving) takes over as samples '
       'accumulate (prior weight 600 samples).'),
    ParamSpec('estimator.energy_variance_correction', 'bool', True, '', None, None,
              'Remove the bias that acceleration noise adds to the discharged and regenerated '
              'energy (two-point correction through the model at a +- sigma_a); '
              'predicted_power itself is not corrected.'),
    ParamSpec('estimator.power_order_selection', 'bool', True, '', None, None,
              'Published predicted_power: the acceleration slope of the order (of '
              'filter_polynomial_order, 3 and 1, over the same window and time) whose power '
              'fits the measured dc_power best so far in the trip (a pair every 4th moving '
              'sample, from 75 pairs on; leaving filter_polynomial_order needs a lower mean '
              'squared error by 3 standard errors, it is taken back once its own is the '
              "lower), taken through the model's slope dP/da. The energies always use "
              'filter_polynomial_order; false: always filter_polynomial_order.'),
    _d('estimator.negative_speed_tolerance_mps', 0.2, 'm/s', 0.0, 5.0,
       'Speeds in (-tolerance, 0) are sensor noise at standstill and read as 0; more negative '
       'speeds are rejected.'),
    _d('estimator.max_speed_mps', 40.0, 'm/s', 1.0, 100.0,
       'Speed samples above this (or negative, NaN, inf) are rejected.'),
    _d('estimator.max_gap_s', 1.0, 's', 0.01, 3600.0,
       'A gap between speed samples longer than this is not integrated across; the filter '
       'restarts.'),
    _d('estimator.power_lag_s', 0.0, 's', -5.0, 5.0,
       'Lag of the measured dc_power behind the speed signal (sensor or ECU latency; diagnose '
       'learns it as time_shift): each prediction refers to its state time plus this lag, and '
       'replay and the online adaptation pair it with the power measured then.'),
    _d('estimator.max_abs_power_w', 1.0e6, 'W', 1.0e3, 1.0e8,
       'Measured dc_power samples with a larger magnitude (or NaN, inf) are rejected.'),
    # --- live estimator: trip reset, online adaptation, energy to go, diagnostics, battery ---
    _d('estimator.reset_backwards_s', 2.0, 's', 0.01, 3600.0,
       'A velocity (or dc_power) stamp more than this far before the previous one (a bag '
       'restarted, the clock jumped) resets the trip state (position, energies, filter) once '
       'three consecutive samples confirm the new timeline (a single outlier is rejected); '
       'smaller backward steps are rejected samples.'),
    _d('estimator.max_future_s', 5.0, 's', 0.0, 3600.0,
       'A velocity, BatteryState (its dc_power and state of charge) or weather stamp more '
       'than this far ahead of the node clock (replay: the log time, velocity) is '
       'rejected (a sensor clock gone wrong must not become the trip\'s time). Not applied '
       'under sim time, where a player faster than real time runs ahead of /clock; there an '
       'outlier stamp is still caught by the timeline check of reset_backwards_s.'),
    ParamSpec('adaptation.enabled', 'bool', True, '', None, None,
              'Adapt mass and rolling resistance online (recursive least squares on the wheel '
              'force from the measured dc_power); the adapted model feeds energy_to_go only, '
              'predicted_power stays the declared model.', read_only=False),
    _d('adaptation.forgetting_factor', 0.999, '-', 0.9, 1.0,
       'RLS exponential forgetting factor per used sample (memory about 1 / (1 - lambda) '
       'samples: 0.999 = 1000 driving samples, 100 s at 10 Hz); 1.0 = no forgetting.'),
    _d('adaptation.initial_mass_std_kg', 3000.0, 'kg', 1.0, 50000.0,
       'Prior standard deviation of the mass around vehicle.mass_kg when adaptation starts.'),
    _d('adaptation.stop_mass_std_kg', 0.0, 'kg', 0.0, 20000.0,
       'Passengers board and alight only at stops: after every standstill of at least 2 s the '
       'mass estimate may move by this much (standard deviation added to its covariance); 0 = '
       'one mass for the whole trip (diagnose --evaluate sets it from the learned segments).'),
    _d('energy_to_go.accel_mps2', 1.0, 'm/s^2', 0.05, 5.0,
       'Acceleration of the planned speed profile (away from stops and up to speed limits).',
       read_only=False),
    _d('energy_to_go.decel_mps2', 1.1, 'm/s^2', 0.05, 5.0,
       'Deceleration of the planned speed profile (into stops, the route end and lower limits).',
       read_only=False),
    _d('energy_to_go.step_m', 10.0, 'm', 0.5, 500.0,
       'Distance step of the planned speed profile and of the energy-to-go table.',
       read_only=False),
    _d('energy_to_go.stop_dwell_scale', 1.0, '-', 0.0, 10.0,
       'Multiplier on the route stop_dwell_s for the auxiliary energy spent standing at stops.',
       read_only=False),
    _d('energy_to_go.recompute_period_s', 10.0, 's', 0.1, 3600.0,
       'The energy-to-go table is recomputed with the adapted model and the current air '
       'density this often (and at once when the mass estimate moves by more than 2 %).',
       read_only=False),
    _d('energy_to_go.publish_rate_hz', 1.0, 'Hz', 1.0, 100.0,
       'Rate of the energy_to_go and soc_at_route_end topics while a route is loaded.',
       read_only=False),
    _d('energy_to_go.observed_ratio_prior_fraction', 0.1, '-', 0.0, 10.0,
       'Blend of the planned-profile energy to go with the consumption observed so far: the '
       'remaining prediction is scaled by 1 + (r - 1) f / (f + f0), r = measured net energy so '
       'far / planned energy for the distance covered, f = covered share of the route, f0 = '
       'this value (0 disables the correction). Absorbs what the planned profile cannot know '
       '(traffic, driver style).', read_only=False),
    _d('energy_to_go.model_error_pct', 5.0, '%', 0.0, 100.0,
       'Stated model error share: the energy_to_go band half-width is at least this '
       'percentage of the prediction (the adaptation uncertainty widens it further); on a '
       'learned route the one-sigma model error share in the band.', read_only=False),
    ParamSpec('energy_to_go.classes', 'string', '', '', None, None,
              'Driving classes of a learned route by the time of day (UTC) at the trip start: '
              'name@HH:MM-HH:MM[+HH:MM-HH:MM...][;name2@...] (learn_route writes it, e.g. '
              'peak@06:30-09:15+15:00-18:30;offpeak@09:15-15:00+18:30-06:30). The first class '
              'whose window holds the start time is used; none (or empty): the class all.'),
    _d('energy_to_go.band_coverage_nominal', 0.9, '-', 0.5, 0.999,
       'Nominal coverage of the energy_to_go band on a learned route: the band is the expected '
       'energy to go -+ z sigma, z the two-sided normal quantile of this share, sigma from the '
       'learned trip-to-trip spread, the adaptation uncertainty and model_error_pct.'),
    _d('diagnose.calibration_uncertainty', 0.015, '-', 0.0, 0.2,
       'Relative uncertainty of the declared mass, C_d and f_r after calibration (diagnose): '
       'an effect must explain more of the residual, and move the trip energy by more (x 1.5), '
       'than mass, C_d and f_r moved within this uncertainty could; calibration error is never '
       'named.'),
    ParamSpec('diagnose.refine_calibration', 'bool', True, '', None, None,
              'After the selection, refine the declared mass (unless a found effect owns it, '
              'mass, or absorbs it, rolling_resistance) on the diagnosed model within '
              'diagnose.calibration_uncertainty and carry it into the learned parameters (the '
              'calibration error is never named, but it is the same on every trip); false: '
              'keep the declared mass.'),
    _d('diagnostics.stale_timeout_s', 2.0, 's', 0.05, 3600.0,
       'An input silent for longer than this (or never received) is reported STALE.',
       read_only=False),
    _d('diagnostics.window_s', 10.0, 's', 0.5, 3600.0,
       'Window of the "in window" diagnostics figures (input rates, rejected samples).',
       read_only=False),
    _d('battery.usable_energy_kwh', 0.0, 'kWh', 0.0, 10000.0,
       'Usable traction battery energy for soc_at_route_end; 0 = derive it from the battery '
       'topic as capacity [Ah] x voltage [V].', read_only=False),
    # --- learned effects (diagnose) ---
    _d('powertrain.drive_efficiency_scale', 1.0, '-', 0.5, 1.5,
       'Multiplier on the powertrain efficiency when driving: the powertrain DC power (loss '
       'map or drive_efficiency, without aux) is divided by it (diagnose effect efficiency).'),
    _d('powertrain.regen_efficiency_scale', 1.0, '-', 0.0, 1.5,
       'Multiplier on the powertrain efficiency when regenerating: the regenerated DC power '
       '(without aux) is multiplied by it (diagnose effect efficiency).'),
)

PARAMS_BY_NAME: dict[str, ParamSpec] = {spec.name: spec for spec in PARAMS}


_RCL_TRUE = frozenset(('Y', 'y', 'yes', 'Yes', 'YES', 'true', 'True', 'TRUE', 'on', 'On', 'ON'))
_RCL_FALSE = frozenset(('N', 'n', 'no', 'No', 'NO', 'false', 'False', 'FALSE', 'off', 'Off',
                        'OFF'))
_RCL_SPECIAL = {f'{sign}.{word}': float(f'{sign or "+"}{word}') for sign in ('', '+', '-')
                for word in ('inf', 'Inf', 'INF')}
_RCL_SPECIAL.update({'.nan': math.nan, '.NaN': math.nan, '.NAN': math.nan})
_C_INT = re.compile(r'[ \t\n\v\f\r]*[+-]?(0[xX][0-9a-fA-F]+|0[0-7]*|[1-9][0-9]*)')
_C_DEC = re.compile(r'[ \t\n\v\f\r]*[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?')
_C_HEX = re.compile(r'[ \t\n\v\f\r]*([+-]?)0[xX]([0-9a-fA-F]+\.?[0-9a-fA-F]*|\.[0-9a-fA-F]+)'
                    r'([pP][+-]?\d+)?')
_C_WORD = re.compile(r'[ \t\n\v\f\r]*[+-]?(inf|infinity|nan(\([0-9A-Za-z_]*\))?)',
                     re.IGNORECASE)


def rcl_scalar(text: str) -> bool | int | float | str:
    """An unquoted YAML scalar as ROS 2's parameter parser reads it (``rcl_yaml_param_parser``).

    rcl (``get_value`` in ``parse.c``) tries, in order: its boolean words, C ``strtol`` with
    base 0 (decimal, ``0x`` hex, leading-``0`` octal; the whole text, no overflow) -> int64,
    C ``strtod`` (decimal with any exponent form such as ``1.0e6`` or ``1e6``, hex floats,
    ``inf``/``nan``; no overflow or underflow) or ``.inf``/``.nan`` -> double, else string.
    PyYAML's YAML 1.1 rules differ (``1.0e6`` is a string there, ``~`` is null, ``0x`` and
    ``08`` differ), so a file could mean one thing to the node and another to the tools;
    reading it this way makes one file mean the same everywhere.
    """
    if text in _RCL_TRUE:
        return True
    if text in _RCL_FALSE:
        return False
    if (match := _C_INT.fullmatch(text)) is not None:
        digits = match.group(1)
        sign = -1 if text.strip().startswith('-') else 1
        base = 16 if digits[:2] in ('0x', '0X') else (8 if digits.startswith('0') else 10)
        value = sign * int(digits[2:] if base == 16 else digits, base)
        if -2**63 <= value < 2**63:
            return value
    if text in _RCL_SPECIAL:
        return _RCL_SPECIAL[text]
    number: float | None = None
    if _C_DEC.fullmatch(text):
        number = float(text)
        mantissa = re.sub(r'[eE].*', '', text)
        if math.isinf(number) or (abs(number) < sys.float_info.min
                                  and any(c in '123456789' for c in mantissa)):
            return text  # strtod: ERANGE (overflow or underflow) -> rcl reads a string
    elif (match := _C_HEX.fullmatch(text)) is not None:
        body = match.group(2) + (match.group(3) or 'p0')
        number = float.fromhex(match.group(1) + '0x' + body)
        if math.isinf(number):
            return text
    elif _C_WORD.fullmatch(text):
        number = float('nan') if 'nan' in text.lower() else float(
            '-inf' if text.strip().startswith('-') else 'inf')
    return text if number is None else number


# libyaml's parser when PyYAML has it (12 ms -> 0.7 ms for config/estimator.yaml); the
# construction below is the same Python code either way.
_SafeLoader = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


class _RclLoader(_SafeLoader):  # type: ignore[misc,valid-type]  # (no PyYAML stubs)
    """PyYAML safe loader whose plain scalars are typed as rcl types them (keys stay text)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        self.flatten_mapping(node)
        mapping: dict[Any, Any] = {}
        for key_node, value_node in node.value:
            key = (self.construct_scalar(key_node) if isinstance(key_node, yaml.ScalarNode)
                   else self.construct_object(key_node, deep=deep))
            mapping[key] = self.construct_object(value_node, deep=deep)
        return mapping


_RclLoader.yaml_implicit_resolvers = {}


def _construct_rcl_str(loader: yaml.SafeLoader, node: yaml.ScalarNode) -> Any:
    value = loader.construct_scalar(node)
    # A plain scalar has style None (Python parser) or '' (libyaml).
    if not node.style and node.tag == 'tag:yaml.org,2002:str' and isinstance(value, str):
        return rcl_scalar(value) if value != '' else None
    return value


_RclLoader.add_constructor('tag:yaml.org,2002:str', _construct_rcl_str)


def load_ros_yaml(text: str) -> Any:
    """Parse a ROS 2 parameters YAML with rcl's scalar typing (see :func:`rcl_scalar`).

    An empty unquoted value (``name:``) reads as None (rcl refuses it: "No value").

    Raises:
        yaml.YAMLError: not valid YAML.
    """
    return yaml.load(text, Loader=_RclLoader)  # noqa: S506 (a SafeLoader subclass)


def flatten_yaml_params(tree: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
    """Flatten nested YAML mappings into dotted names (``{'a': {'b': 1}} -> {'a.b': 1}``)."""
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        name = f'{prefix}{key}'
        if isinstance(value, Mapping):
            flat.update(flatten_yaml_params(value, name + '.'))
        else:
            flat[name] = value
    return flat


def _check_type(spec: ParamSpec, value: Any) -> Any:
    kind = spec.ptype
    if kind == 'double':
        if isinstance(value, bool) or not isinstance(value, float):
            if isinstance(value, int) and not isinstance(value, bool):
                raise ParamError(f'{spec.name}: expected a floating-point number, got the '
                                 f'integer {value!r} (ROS 2 refuses it too: write {value}.0)')
            raise ParamError(f'{spec.name}: expected a floating-point number [{spec.unit}], '
                             f'got {value!r}')
        if not math.isfinite(value):
            raise ParamError(f'{spec.name}: must be finite, got {value!r}')
    elif kind == 'int':
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamError(f'{spec.name}: expected an integer, got {value!r}')
    elif kind == 'bool':
        if not isinstance(value, bool):
            raise ParamError(f'{spec.name}: expected true or false, got {value!r}')
    elif kind == 'string':
        if not isinstance(value, str):
            raise ParamError(f'{spec.name}: expected a string, got {value!r}')
        if spec.choices and value not in spec.choices:
            raise ParamError(f'{spec.name}: {value!r} is not one of '
                             f'{", ".join(spec.choices)}')
    if (spec.min is not None and spec.max is not None and kind in ('double', 'int')
            and not spec.min <= value <= spec.max):
        raise ParamError(f'{spec.name}: {value!r} is outside the allowed range '
                         f'[{spec.min:g}, {spec.max:g}] {spec.unit}'.rstrip())
    return value


def validate_params(given: Mapping[str, Any]) -> dict[str, Any]:
    """Check dotted-name parameters against :data:`PARAMS` and fill in defaults.

    Args:
        given: Parameter name -> value (as YAML or ROS 2 delivers them).

    Returns:
        A complete mapping of every parameter in :data:`PARAMS`.

    Raises:
        ParamError: naming the first unknown, missing, wrongly typed or out-of-range parameter.
    """
    unknown = sorted(set(given) - set(PARAMS_BY_NAME) - {'use_sim_time'})
    if unknown:
        raise ParamError(f'{unknown[0]}: unknown parameter (known: see README "Parameters")')
    out: dict[str, Any] = {}
    for spec in PARAMS:
        if spec.name in given:
            out[spec.name] = _check_type(spec, given[spec.name])
        elif spec.required:
            raise ParamError(f'{spec.name}: required parameter is missing '
                             f'({spec.description})')
        else:
            out[spec.name] = spec.default
    return out


@dataclass(frozen=True)
class ParamsFile:
    """A validated parameters file: complete values and the folder relative paths refer to."""

    values: dict[str, Any]
    base_dir: Path
    path: Path | None = None

    def __getitem__(self, name: str) -> Any:
        return self.values[name]

    def resolve(self, name: str) -> Path | None:
        """Absolute path of a file parameter (relative to the parameters file), None if empty."""
        value = self.values[name]
        if not value:
            return None
        candidate = Path(os.path.expanduser(value))
        return candidate if candidate.is_absolute() else (self.base_dir / candidate)


def extract_node_params(doc: Any, node_name: str = NODE_NAME) -> dict[str, Any]:
    """Pick the ``ros__parameters`` of ``node_name`` (or of the ``/**`` wildcard) from a YAML doc.

    Raises:
        ParamError: if the document has no ``ros__parameters`` section for the node.
    """
    if not isinstance(doc, Mapping):
        raise ParamError('parameters file: expected a mapping "estimator: ros__parameters: ..."')
    merged: dict[str, Any] = {}
    found = False
    for key in ('/**', node_name, '/' + node_name):
        section = doc.get(key)
        if isinstance(section, Mapping) and isinstance(section.get('ros__parameters'), Mapping):
            merged.update(flatten_yaml_params(section['ros__parameters']))
            found = True
    if not found:
        raise ParamError(f'parameters file: no "{node_name}: ros__parameters:" section')
    return merged


def load_params_file(path: str | os.PathLike[str], node_name: str = NODE_NAME,
                     overrides: Mapping[str, Any] | None = None) -> ParamsFile:
    """Load and validate a ROS 2 parameters YAML; the one loader the node and the tools share.

    Args:
        path: The parameters YAML.
        node_name: Node whose ``ros__parameters`` are read (``/**`` is merged in too).
        overrides: Dotted-name values that replace the file's (e.g. from the command line).

    Raises:
        ParamError: the file is missing or unreadable, or a parameter is bad (named).
    """
    file_path = Path(path)
    doc = _read_yaml_document(file_path)
    try:
        given = extract_node_params(doc, node_name)
        if overrides:
            given.update(overrides)
        values = validate_params(given)
    except ParamError as err:  # name the file too: a run reads several
        raise ParamError(f'{err} (parameters file {file_path})') from err
    return ParamsFile(values=values, base_dir=file_path.resolve().parent, path=file_path)


def _read_yaml_document(file_path: Path) -> Any:
    """The parsed YAML of a parameters file (floats as rcl reads them).

    Raises:
        ParamError: the file is missing or unreadable, not UTF-8, or not YAML (named).
    """
    try:
        text = file_path.read_text(encoding='utf-8')
    except OSError as err:
        raise ParamError(f'parameters file {file_path}: cannot read ({err.strerror})') from err
    except UnicodeDecodeError as err:
        raise ParamError(f'parameters file {file_path}: not a UTF-8 text file (byte '
                         f'{err.start})') from err
    try:
        return load_ros_yaml(text)
    except yaml.YAMLError as err:
        raise ParamError(f'parameters file {file_path}: not valid YAML ({err})'
                         .replace('\n', ' ')) from err


def check_params_yaml(path: str | os.PathLike[str]) -> None:
    """Check a parameters file as far as rcl's parser would refuse it, without rcl.

    The node calls this before ``rclpy.init`` so that a missing, unreadable or unparsable
    file is refused with one line naming it (rcl would print its own error first).

    Raises:
        ParamError: the file is missing, unreadable, not UTF-8, not YAML, not a mapping of
            node sections, or has a parameter without a value.
    """
    file_path = Path(path)
    doc = _read_yaml_document(file_path)
    if not isinstance(doc, Mapping) or not all(isinstance(v, Mapping) for v in doc.values()):
        raise ParamError(f'parameters file {file_path}: expected node sections '
                         '("estimator: ros__parameters: ...")')
    for section in doc.values():
        tree = section.get('ros__parameters')
        if tree is None:
            continue
        if not isinstance(tree, Mapping):
            raise ParamError(f'parameters file {file_path}: ros__parameters must be a mapping')
        for name, value in flatten_yaml_params(tree).items():
            if value is None:
                raise ParamError(f'{name}: no value in parameters file {file_path}')


def params_to_yaml(values: Mapping[str, Any], node_name: str = NODE_NAME,
                   comments: str = '') -> str:
    """Render dotted parameters as a ROS 2 parameters YAML (nested), loadable by both sides."""
    tree: dict[str, Any] = {}
    for name, value in values.items():
        if name not in PARAMS_BY_NAME:
            continue
        node = tree
        parts = name.split('.')
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = float(value) if PARAMS_BY_NAME[name].ptype == 'double' else value
    body: str = yaml.safe_dump({node_name: {'ros__parameters': tree}}, sort_keys=False)
    header = ''.join(f'# {line}\n' for line in comments.splitlines()) if comments else ''
    return header + body


def _default_text(spec: ParamSpec) -> str:
    if spec.required:
        return 'required'
    if isinstance(spec.default, bool):
        return str(spec.default).lower()
    if spec.default == '':
        return '(empty)'
    return repr(spec.default).strip("'")


def params_markdown_table() -> str:
    """The README parameters table, generated from :data:`PARAMS` (a test keeps them equal)."""
    lines = ['| name | type | default | unit | range | meaning |',
             '|---|---|---|---|---|---|']
    for spec in PARAMS:
        rng = (f'[{spec.min:g}, {spec.max:g}]' if spec.min is not None and spec.max is not None
               else '')
        ro = '' if spec.read_only else ' (may change at run time)'
        lines.append(f'| `{spec.name}` | {spec.ptype} | {_default_text(spec)} | {spec.unit} | '
                     f'{rng} | {spec.description}{ro} |')
    return '\n'.join(lines) + '\n'


README_BEGIN = ('<!-- PARAMS:BEGIN (generated: python -m busenergy_ros.core.params '
                '--update-readme) -->')
README_END = '<!-- PARAMS:END -->'


def update_readme(path: str | os.PathLike[str]) -> bool:
    """Rewrite the generated parameters table between the README markers; True if changed."""
    readme = Path(path)
    text = readme.read_text(encoding='utf-8')
    start, end = text.index(README_BEGIN) + len(README_BEGIN), text.index(README_END)
    new = text[:start] + '\n' + params_markdown_table() + text[end:]
    if new != text:
        readme.write_text(new, encoding='utf-8')
    return new != text


if __name__ == '__main__':
    import sys
    if sys.argv[1:2] == ['--update-readme']:
        update_readme(sys.argv[2] if len(sys.argv) > 2 else 'README.md')
    else:
        print(params_markdown_table(), end='')

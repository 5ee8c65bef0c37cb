"""Typed settings: the parameters, the loss map and the route, resolved once at the edge.

The parameters file (CONTRACT section 3) is checked against the one parameter table
(:data:`~busenergy_ros.core.params.PARAMS`) and turned into frozen dataclasses, one per section
(vehicle, powertrain, environment, route, estimator, adaptation, energy to go, diagnostics,
diagnose, battery, node). The files the parameters name -- the loss map and the route -- are
read here, once, by :func:`load_settings` (the tools) or :func:`settings_from_values` (the
node, from its ROS parameters); the rest of the core receives :class:`Settings` and reads
neither files nor dotted names.

Every table entry is exactly one field (its metadata ``param`` names the entry, its default is
the table's, a test keeps the two equal); the fields without ``param`` hold what was loaded
from the files. A run-time parameter change is a new :class:`Settings`
(:meth:`Settings.with_values`, through :func:`dataclasses.replace`): what was loaded stays.
"""
from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from busenergy_ros.core.estimator import read_route_cached
from busenergy_ros.core.model import load_loss_map as read_loss_map_cached
from busenergy_ros.core.params import (PARAMS, PARAMS_BY_NAME, ParamsFile, load_params_file,
                                       validate_params)
from busenergy_ros.core.powertrain import LossMap
from busenergy_ros.core.route import Route


def _p(name: str) -> Any:
    """A field holding the table parameter ``name`` (default: the table's, if any)."""
    spec = PARAMS_BY_NAME[name]
    if spec.required:
        return field(metadata={'param': name})
    return field(default=spec.default, metadata={'param': name})


def _loaded() -> Any:
    """A field holding what the loader read from a file the parameters name (None: none)."""
    return field(default=None, compare=False, repr=False)


@dataclass(frozen=True, kw_only=True)
class NodeSettings:
    """Identity and input kinds of the node (``vehicle_id``, ``inputs.*``)."""

    vehicle_id: str = _p('vehicle_id')
    velocity_type: str = _p('inputs.velocity_type')
    dc_power_source: str = _p('inputs.dc_power_source')


@dataclass(frozen=True, kw_only=True)
class VehicleSettings:
    """The vehicle (``vehicle.*``), SI."""

    mass_kg: float = _p('vehicle.mass_kg')
    rotating_mass_factor: float = _p('vehicle.rotating_mass_factor')
    frontal_area_m2: float = _p('vehicle.frontal_area_m2')
    drag_coefficient: float = _p('vehicle.drag_coefficient')
    rolling_resistance_coefficient: float = _p('vehicle.rolling_resistance_coefficient')
    wheel_radius_m: float = _p('vehicle.wheel_radius_m')
    gear_ratio: float = _p('vehicle.gear_ratio')
    max_payload_kg: float = _p('vehicle.max_payload_kg')


@dataclass(frozen=True, kw_only=True)
class PowertrainSettings:
    """The powertrain (``powertrain.*``); ``loss_map`` is the loaded ``loss_map_file``."""

    loss_map_file: str = _p('powertrain.loss_map_file')
    drive_efficiency: float = _p('powertrain.drive_efficiency')
    regen_efficiency: float = _p('powertrain.regen_efficiency')
    max_regen_power_w: float = _p('powertrain.max_regen_power_w')
    regen_min_speed_mps: float = _p('powertrain.regen_min_speed_mps')
    regen_fade_speed_mps: float = _p('powertrain.regen_fade_speed_mps')
    aux_power_w: float = _p('powertrain.aux_power_w')
    max_motor_torque_nm: float = _p('powertrain.max_motor_torque_nm')
    max_motor_power_w: float = _p('powertrain.max_motor_power_w')
    drive_efficiency_scale: float = _p('powertrain.drive_efficiency_scale')
    regen_efficiency_scale: float = _p('powertrain.regen_efficiency_scale')
    #: The loss map read from ``loss_map_file`` (None: the two constant efficiencies).
    loss_map: LossMap | None = _loaded()
    #: Absolute path of ``loss_map_file`` (None: empty).
    loss_map_path: Path | None = _loaded()


@dataclass(frozen=True, kw_only=True)
class EnvironmentSettings:
    """The surroundings the model assumes (``environment.*``)."""

    headwind_mps: float = _p('environment.headwind_mps')
    gravity_mps2: float = _p('environment.gravity_mps2')


@dataclass(frozen=True, kw_only=True)
class RouteSettings:
    """The route (``route_file``, ``route.*``); ``route`` is the loaded route file."""

    route_file: str = _p('route_file')
    grade_smoothing_m: float = _p('route.grade_smoothing_m')
    #: The route read from ``route_file`` (or the tool's ``--route``); None: no route.
    route: Route | None = _loaded()
    #: Where ``route`` came from (absolute path; None: no route).
    route_path: Path | None = _loaded()


@dataclass(frozen=True, kw_only=True)
class EstimatorSettings:
    """Sample acceptance, the speed filter and the timeline rules (``estimator.*``)."""

    derivative_window_samples: int = _p('estimator.derivative_window_samples')
    filter_window_samples: int = _p('estimator.filter_window_samples')
    filter_polynomial_order: int = _p('estimator.filter_polynomial_order')
    speed_noise_mps: float = _p('estimator.speed_noise_mps')
    energy_variance_correction: bool = _p('estimator.energy_variance_correction')
    power_order_selection: bool = _p('estimator.power_order_selection')
    negative_speed_tolerance_mps: float = _p('estimator.negative_speed_tolerance_mps')
    max_speed_mps: float = _p('estimator.max_speed_mps')
    max_gap_s: float = _p('estimator.max_gap_s')
    power_lag_s: float = _p('estimator.power_lag_s')
    max_abs_power_w: float = _p('estimator.max_abs_power_w')
    reset_backwards_s: float = _p('estimator.reset_backwards_s')
    max_future_s: float = _p('estimator.max_future_s')


@dataclass(frozen=True, kw_only=True)
class AdaptationSettings:
    """Online adaptation of mass and rolling resistance (``adaptation.*``)."""

    enabled: bool = _p('adaptation.enabled')
    forgetting_factor: float = _p('adaptation.forgetting_factor')
    initial_mass_std_kg: float = _p('adaptation.initial_mass_std_kg')
    stop_mass_std_kg: float = _p('adaptation.stop_mass_std_kg')


@dataclass(frozen=True, kw_only=True)
class EnergyToGoSettings:
    """The planned speed profile, the energy-to-go table and its band (``energy_to_go.*``)."""

    accel_mps2: float = _p('energy_to_go.accel_mps2')
    decel_mps2: float = _p('energy_to_go.decel_mps2')
    step_m: float = _p('energy_to_go.step_m')
    stop_dwell_scale: float = _p('energy_to_go.stop_dwell_scale')
    recompute_period_s: float = _p('energy_to_go.recompute_period_s')
    publish_rate_hz: float = _p('energy_to_go.publish_rate_hz')
    observed_ratio_prior_fraction: float = _p('energy_to_go.observed_ratio_prior_fraction')
    model_error_pct: float = _p('energy_to_go.model_error_pct')
    classes: str = _p('energy_to_go.classes')
    band_coverage_nominal: float = _p('energy_to_go.band_coverage_nominal')


@dataclass(frozen=True, kw_only=True)
class DiagnosticsSettings:
    """The node's ``/diagnostics`` (``diagnostics.*``)."""

    stale_timeout_s: float = _p('diagnostics.stale_timeout_s')
    window_s: float = _p('diagnostics.window_s')


@dataclass(frozen=True, kw_only=True)
class DiagnoseSettings:
    """The ``diagnose`` method (``diagnose.*``)."""

    calibration_uncertainty: float = _p('diagnose.calibration_uncertainty')
    refine_calibration: bool = _p('diagnose.refine_calibration')


@dataclass(frozen=True, kw_only=True)
class BatterySettings:
    """The traction battery (``battery.*``)."""

    usable_energy_kwh: float = _p('battery.usable_energy_kwh')


#: Section attribute of :class:`Settings` -> its dataclass.
SECTIONS: dict[str, type[Any]] = {
    'node': NodeSettings, 'vehicle': VehicleSettings, 'powertrain': PowertrainSettings,
    'environment': EnvironmentSettings, 'route': RouteSettings, 'estimator': EstimatorSettings,
    'adaptation': AdaptationSettings, 'energy_to_go': EnergyToGoSettings,
    'diagnostics': DiagnosticsSettings, 'diagnose': DiagnoseSettings,
    'battery': BatterySettings,
}


def _field_map() -> dict[str, tuple[str, str]]:
    out: dict[str, tuple[str, str]] = {}
    for section, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            name = f.metadata.get('param')
            if name is not None:
                if name in out:
                    raise AssertionError(f'{name}: two settings fields')  # pragma: no cover
                out[name] = (section, f.name)
    return out


#: Table parameter name -> (section, field) of :class:`Settings`.
FIELD_OF: dict[str, tuple[str, str]] = _field_map()


@dataclass(frozen=True, kw_only=True)
class Settings:
    """Every setting of the estimator, typed, with the loss map and the route loaded.

    Attributes:
        base_dir: Folder relative file names refer to (the parameters file's folder).
        path: The parameters file (None: built from values, e.g. the node's parameters).
    """

    node: NodeSettings
    vehicle: VehicleSettings
    powertrain: PowertrainSettings
    environment: EnvironmentSettings
    route: RouteSettings
    estimator: EstimatorSettings
    adaptation: AdaptationSettings
    energy_to_go: EnergyToGoSettings
    diagnostics: DiagnosticsSettings
    diagnose: DiagnoseSettings
    battery: BatterySettings
    base_dir: Path = field(default_factory=Path.cwd)
    path: Path | None = None

    @property
    def values(self) -> dict[str, Any]:
        """The parameters as dotted names (complete; what a parameters file would hold)."""
        return {name: getattr(getattr(self, sec), attr) for name, (sec, attr) in
                FIELD_OF.items()}

    def params_file(self) -> ParamsFile:
        """The same parameters as a :class:`ParamsFile` (for writing a learned file)."""
        return ParamsFile(values=self.values, base_dir=self.base_dir, path=self.path)

    def with_values(self, changes: Mapping[str, Any]) -> Settings:
        """A copy with some parameters (dotted names) replaced, checked against the table.

        The loaded loss map and route are kept: a change of ``route_file`` or
        ``powertrain.loss_map_file`` takes a new route or map (:meth:`with_route`,
        :meth:`with_loss_map`); this only records the name.

        Raises:
            ParamError: an unknown, wrongly typed or out-of-range parameter (named).
        """
        checked = validate_params({**self.values, **changes})
        by_section: dict[str, dict[str, Any]] = {}
        for name in changes:
            sec, attr = FIELD_OF[name]
            by_section.setdefault(sec, {})[attr] = checked[name]
        return dataclasses.replace(self, **{
            sec: dataclasses.replace(getattr(self, sec), **attrs)
            for sec, attrs in by_section.items()})

    def with_route(self, route: Route | None, route_path: Path | None = None) -> Settings:
        """A copy with another (loaded) route; ``route_path`` names where it came from."""
        return dataclasses.replace(self, route=dataclasses.replace(
            self.route, route=route, route_path=route_path,
            route_file=str(route_path) if route_path is not None and route is not None
            else self.route.route_file))

    def with_loss_map(self, loss_map: LossMap | None, path: Path | None = None) -> Settings:
        """A copy with another (loaded) loss map."""
        return dataclasses.replace(self, powertrain=dataclasses.replace(
            self.powertrain, loss_map=loss_map, loss_map_path=path))


def resolve_path(value: str, base_dir: Path) -> Path | None:
    """Absolute path of a file parameter (relative: to ``base_dir``); None if empty."""
    if not value:
        return None
    candidate = Path(os.path.expanduser(value))
    return candidate if candidate.is_absolute() else base_dir / candidate


def settings_from_values(values: Mapping[str, Any], base_dir: Path | None = None,
                         path: Path | None = None, *,
                         route_override: str | os.PathLike[str] | None = None,
                         load_route: bool = True, load_loss_map: bool = True) -> Settings:
    """Check parameters (dotted names) against the table, read their loss map and route.

    Args:
        values: Parameter name -> value (missing ones take the table's defaults).
        base_dir: Folder relative file names refer to (default: the working directory).
        path: The parameters file the values came from, if any.
        route_override: A route file that replaces ``route_file`` (a tool's ``--route``).
        load_route: False: do not read the route (``route.route`` stays None).
        load_loss_map: False: do not read the loss map (``powertrain.loss_map`` stays None:
            for what needs no powertrain, e.g. a coastdown fit).

    Raises:
        ParamError: a parameter is bad (named). LossMapError, RouteError: a file is bad.
        OSError: a file cannot be read.
    """
    checked = validate_params(values)
    base = Path.cwd() if base_dir is None else base_dir
    kwargs: dict[str, dict[str, Any]] = {sec: {} for sec in SECTIONS}
    for name, (sec, attr) in FIELD_OF.items():
        kwargs[sec][attr] = checked[name]
    lm_path = resolve_path(checked['powertrain.loss_map_file'], base)
    # Read once per process while a file is unchanged (a batch worker loads the same
    # parameters file per trip): the cached readers of model and estimator.
    kwargs['powertrain']['loss_map'] = (read_loss_map_cached(lm_path)
                                        if lm_path and load_loss_map else None)
    kwargs['powertrain']['loss_map_path'] = lm_path
    route_path = (Path(route_override) if route_override is not None
                  else resolve_path(checked['route_file'], base))
    route = None
    if route_path is not None and load_route:
        route = read_route_cached(route_path, checked['route.grade_smoothing_m'])
    kwargs['route']['route'] = route
    kwargs['route']['route_path'] = route_path if route is not None else None
    sections = {sec: SECTIONS[sec](**kw) for sec, kw in kwargs.items()}
    return Settings(**sections, base_dir=base, path=path)


def load_settings(source: str | os.PathLike[str] | ParamsFile,
                  route_override: str | os.PathLike[str] | None = None, *,
                  overrides: Mapping[str, Any] | None = None,
                  load_route: bool = True, load_loss_map: bool = True) -> Settings:
    """The one loader of the tools: the parameters file, its loss map and its route.

    Args:
        source: The parameters YAML (CONTRACT section 3), or one the tool already read with
            :func:`~busenergy_ros.core.params.load_params_file` (to name its files as inputs).
        route_override: A route CSV that replaces ``route_file`` (``--route``).
        overrides: Dotted-name values that replace the file's (checked like the file's).
        load_route: False: do not read the route.
        load_loss_map: False: do not read the loss map.

    Raises:
        ParamError, LossMapError, RouteError, OSError: naming the bad file or parameter.
    """
    if isinstance(source, ParamsFile):
        pf = source
        values = {**pf.values, **overrides} if overrides else pf.values
    else:
        pf = load_params_file(source, overrides=overrides)
        values = pf.values
    return settings_from_values(values, pf.base_dir, pf.path,
                                route_override=route_override, load_route=load_route,
                                load_loss_map=load_loss_map)


__all__ = ['FIELD_OF', 'PARAMS', 'SECTIONS', 'AdaptationSettings', 'BatterySettings',
           'DiagnoseSettings', 'DiagnosticsSettings', 'EnergyToGoSettings', 'EnvironmentSettings',
           'EstimatorSettings', 'NodeSettings', 'PowertrainSettings', 'RouteSettings', 'Settings',
           'VehicleSettings', 'load_settings', 'resolve_path',
           'settings_from_values']

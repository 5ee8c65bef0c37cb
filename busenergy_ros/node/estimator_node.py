"""The live estimator node (``ros2 run busenergy_ros estimator``, CONTRACT section 1).

Thin rclpy glue around :class:`busenergy_ros.core.live.LiveEstimator`: the constructor only
declares parameters, builds the core and wires topics and timers; each callback converts the
message to floats (:mod:`busenergy_ros.node.conversions`), calls the core and publishes. No
callback ever raises: an unexpected exception is counted, logged (throttled) and reported in
``/diagnostics``.

Topics (relative names, so ``__ns:=`` and ``-r`` remapping work):

* in (``qos_profile_sensor_data`` with a deeper queue, so both reliable and best-effort
  publishers connect): ``velocity``, ``powertrain/dc_power``, ``weather/temperature``,
  ``weather/pressure``, ``weather/humidity``, ``battery`` (optional).
* out: ``predicted_power`` (reliable, depth 10), ``energy_to_go``, ``energy_to_go_band``,
  ``soc_at_route_end`` and ``soc_at_route_end_band`` (reliable + transient-local, depth 1: a
  late subscriber gets the latest value at once), ``/diagnostics`` (reliable, 1 Hz).

Time: a velocity, weather or battery sample's time is its ``header.stamp`` (the node clock's
now when the stamp is zero); a ``dc_power`` sample's time is its receive time on the node clock
(ROS time from ``/clock`` with ``use_sim_time``). Timers run on the node clock. When the clock
jumps backwards (a looped bag) the trip state is reset and a WARN says so.
"""
from __future__ import annotations

import math
import os
import sys
import time
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import rclpy
from rclpy.clock import ClockChange, JumpThreshold, TimeJump
from rclpy.duration import Duration
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterException, ParameterNotDeclaredException,
                              ParameterUninitializedException)
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.utilities import try_shutdown
from rclpy.parameter import Parameter
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import BatteryState, FluidPressure, RelativeHumidity, Temperature
from std_msgs.msg import Float64, Float64MultiArray
from std_srvs.srv import Trigger

from busenergy_ros.core.constants import J_PER_KWH
from busenergy_ros.core.estimator import ArrivalClock
from busenergy_ros.core.params import (NODE_NAME, PARAMS, PARAMS_BY_NAME, ParamError,
                                       ParamsFile, ParamSpec, validate_params)
from busenergy_ros.core.powertrain import LossMapError
from busenergy_ros.core.route import RouteError
from busenergy_ros.node import conversions as conv
from busenergy_ros.node.diagnostics import make_array, status_to_msg
from busenergy_ros.node.params_files import FileSections, refusal_reason
from busenergy_ros.node.rosargs import strip_ros_args

EXIT_OK = 0
EXIT_BAD_CONFIG = 2

#: Depth of the input queues: 2 s of 100 Hz speed samples, so a burst (a bag replayed faster
#: than real time, a slow callback) is absorbed instead of dropped.
INPUT_QUEUE_DEPTH = 200
#: Period of /diagnostics [s] on the node clock.
DIAGNOSTICS_PERIOD_S = 1.0
#: Minimum wall time between two identical WARN log lines [s].
WARN_REPEAT_S = 30.0
#: Throttle for per-sample log lines (rejected samples, callback errors) [s].
SAMPLE_LOG_THROTTLE_S = 5.0

#: Parameters the ROS 2 client library itself understands; not ours to refuse.
ROS_PARAMETER_NAMES = frozenset({'use_sim_time', 'start_type_description_service'})
ROS_PARAMETER_PREFIXES = ('qos_overrides.',)

#: Parameters that name files (relative: against the parameters file that set them).
FILE_PARAMETERS = ('route_file', 'powertrain.loss_map_file')

INPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=INPUT_QUEUE_DEPTH,
                       reliability=qos_profile_sensor_data.reliability,
                       durability=qos_profile_sensor_data.durability)
PREDICTED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                           reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.VOLATILE)
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)

_PTYPES = {'double': ParameterType.PARAMETER_DOUBLE, 'int': ParameterType.PARAMETER_INTEGER,
           'bool': ParameterType.PARAMETER_BOOL, 'string': ParameterType.PARAMETER_STRING}


def _ros_arg_blocks(args: Sequence[str] | None) -> list[list[str]]:
    blocks: list[list[str]] = []
    inside = False
    for arg in args or ():
        if arg == '--ros-args':
            inside = True
            blocks.append([])
        elif arg == '--':
            inside = False
        elif inside:
            blocks[-1].append(arg)
    return blocks


def find_params_files(*arg_lists: Sequence[str] | None) -> list[Path]:
    """Every ``--params-file F`` inside ``--ros-args`` blocks, in order (later ones win)."""
    found: list[Path] = []
    for args in arg_lists:
        for block in _ros_arg_blocks(args):
            for i, arg in enumerate(block):
                if arg == '--params-file' and i + 1 < len(block):
                    found.append(Path(block[i + 1]))
                elif arg.startswith('--params-file='):
                    found.append(Path(arg.split('=', 1)[1]))
    return found


def find_params_file(*arg_lists: Sequence[str] | None) -> Path | None:
    """The last ``--params-file F`` inside a ``--ros-args`` block of the given argument lists.

    Later lists win (pass the global arguments first, the node's own ``cli_args`` last).
    """
    files = find_params_files(*arg_lists)
    return files[-1] if files else None


def command_line_params(*arg_lists: Sequence[str] | None) -> set[str]:
    """Names given with ``-p NAME:=VALUE`` / ``--param NAME:=VALUE`` (they beat files)."""
    names: set[str] = set()
    for args in arg_lists:
        for block in _ros_arg_blocks(args):
            for i, arg in enumerate(block):
                if arg in ('-p', '--param') and i + 1 < len(block) and ':=' in block[i + 1]:
                    names.add(block[i + 1].split(':=', 1)[0])
    return names


def file_param_folders(files: Sequence[Path], names: Sequence[str], node_name: str,
                       fqn: str) -> dict[str, Path]:
    """For each file parameter, the folder of the last parameters file that sets it.

    A file sets it in a section that applies to this node: ``/**``, ``/**/<name>``, the node
    name or its fully qualified name (with or without the leading slash).
    """
    import yaml

    from busenergy_ros.core.params import flatten_yaml_params, load_ros_yaml
    keys = {'/**', f'/**/{node_name}', node_name, f'/{node_name}', fqn, fqn.lstrip('/')}
    folders: dict[str, Path] = {}
    for path in files:
        try:
            doc = load_ros_yaml(path.read_text(encoding='utf-8'))
        except (OSError, ValueError, yaml.YAMLError):
            continue  # rcl already refused or read it; nothing to resolve from here
        if not isinstance(doc, dict):
            continue
        for key, section in doc.items():
            if key not in keys or not isinstance(section, dict):
                continue
            tree = section.get('ros__parameters')
            if isinstance(tree, dict):
                for name in flatten_yaml_params(tree):
                    if name in names:
                        folders[name] = path.resolve().parent
    return folders


def descriptor_for(spec: ParamSpec) -> ParameterDescriptor:
    """The ``ParameterDescriptor`` of one :data:`PARAMS` entry (unit, range, when it may change).

    ``read_only`` stays false even for the start-up parameters: rclpy would refuse those with
    a bare "Trying to set a read-only parameter"; the node's own callback refuses them with
    the reason instead (``additional_constraints`` says which kind a parameter is).
    """
    unit = f' [{spec.unit}]' if spec.unit and spec.unit != '-' else ''
    default = 'required' if spec.required else f'default {spec.default!r}'
    when = ('may change at run time' if not spec.read_only
            else 'fixed at start-up: a change is refused with the reason')
    choices = f'; one of: {", ".join(spec.choices)}' if spec.choices else ''
    desc = ParameterDescriptor(name=spec.name, type=_PTYPES[spec.ptype],
                               description=f'{spec.description}{unit} ({default})',
                               additional_constraints=f'{when}{choices}',
                               read_only=False)
    if spec.min is not None and spec.max is not None:
        if spec.ptype == 'double':
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(spec.min), to_value=float(spec.max), step=0.0)]
        elif spec.ptype == 'int':
            desc.integer_range = [IntegerRange(
                from_value=int(spec.min), to_value=int(spec.max), step=1)]
    return desc


def is_ros_parameter(name: str) -> bool:
    """True for parameters of the client library itself (``use_sim_time``, QoS overrides)."""
    return name in ROS_PARAMETER_NAMES or name.startswith(ROS_PARAMETER_PREFIXES)


def _finite(value: float | None) -> bool:
    return value is not None and math.isfinite(value)


class EstimatorNode(Node):
    """The ``estimator`` node: parameters -> :class:`LiveEstimator`; topics in and out.

    Args:
        node_name: Node name (the parameters file section it reads).
        context: rclpy context (tests use a private one).
        cli_args: Node-specific ROS arguments (``['--ros-args', '--params-file', F]``).
        namespace: Node namespace.
        global_args: The process arguments given to ``rclpy.init`` (searched for
            ``--params-file`` to resolve relative file parameters); default ``sys.argv``.

    Raises:
        ParamError: a parameter is unknown, missing, wrongly typed or out of range (named).
        RouteError, LossMapError: the route or loss-map file cannot be used.
    """

    def __init__(self, node_name: str = NODE_NAME, *, context: Any = None,
                 cli_args: list[str] | None = None, namespace: str | None = None,
                 global_args: Sequence[str] | None = None) -> None:
        super().__init__(node_name, context=context, cli_args=cli_args, namespace=namespace)
        try:
            self._setup(cli_args, sys.argv if global_args is None else global_args)
        except BaseException:
            self.destroy_node()
            raise

    # ---- construction ---------------------------------------------------------------------
    def _setup(self, cli_args: Sequence[str] | None, global_args: Sequence[str]) -> None:
        from busenergy_ros.core.live import LiveEstimator
        from busenergy_ros.core.settings import settings_from_values

        params_files = find_params_files(global_args, cli_args)
        params_path = params_files[-1] if params_files else None
        declared = self._declare_and_read_parameters(
            params_files, command_line_params(global_args, cli_args))
        # The one place the node resolves its configuration: typed settings with the loss
        # map and the route loaded; a run-time change makes a new one (_apply).
        self.settings = settings_from_values(declared.values, declared.base_dir, declared.path)
        self.live = LiveEstimator(self.settings)
        node = self.settings.node
        self.vehicle_id = node.vehicle_id or self.get_fully_qualified_name()
        self._velocity_type = node.velocity_type
        self._power_from_battery = node.dc_power_source == 'battery_state'
        # dc_power has no stamp: its sample times come from the receive times, de-jittered.
        self._power_clock = ArrivalClock(max_gap_s=self.settings.estimator.max_gap_s)
        self.callback_errors = 0
        self._callback_error_ticks: deque[tuple[float, int]] = deque()
        self.clock_resets = 0
        self._last_status: dict[str, tuple[int, str, float]] = {}
        self._last_log_wall_s: dict[str, float] = {}
        self._waiting_for_clock_logged = False

        # The standard QoS overrides apply to the outputs too, e.g. a deeper predicted_power
        # queue for a lossless replay faster than real time:
        # -p qos_overrides./predicted_power.publisher.depth:=1000
        overridable = QoSOverridingOptions.with_default_policies()
        self._pub_power = self.create_publisher(Float64, 'predicted_power', PREDICTED_QOS,
                                                qos_overriding_options=overridable)
        self._pub_etg = self.create_publisher(Float64, 'energy_to_go', LATCHED_QOS,
                                              qos_overriding_options=overridable)
        self._pub_band = self.create_publisher(Float64MultiArray, 'energy_to_go_band',
                                               LATCHED_QOS, qos_overriding_options=overridable)
        self._pub_soc = self.create_publisher(Float64, 'soc_at_route_end', LATCHED_QOS,
                                              qos_overriding_options=overridable)
        self._pub_soc_band = self.create_publisher(Float64MultiArray, 'soc_at_route_end_band',
                                                   LATCHED_QOS,
                                                   qos_overriding_options=overridable)
        self._pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', DIAGNOSTICS_QOS)
        self._power_msg = Float64()

        # Sensor-data QoS by default (takes reliable and best-effort publishers); the standard
        # ROS 2 QoS overrides may make an input reliable for lossless bag replay, e.g.
        # -p qos_overrides./velocity.subscription.reliability:=reliable
        velocity: tuple[Any, str, Any] = (
            (Odometry, 'velocity', self._on_odometry) if self._velocity_type == 'odometry'
            else (TwistStamped, 'velocity', self._on_velocity))
        inputs: list[tuple[Any, str, Any]] = [
            velocity,
            (Temperature, 'weather/temperature', self._on_temperature),
            (FluidPressure, 'weather/pressure', self._on_pressure),
            (RelativeHumidity, 'weather/humidity', self._on_humidity),
            (BatteryState, 'battery', self._on_battery)]
        if not self._power_from_battery:
            inputs.insert(1, (Float64, 'powertrain/dc_power', self._on_power))
        for msg_type, topic, callback in inputs:
            self.create_subscription(
                msg_type, topic, callback, INPUT_QOS,
                qos_overriding_options=QoSOverridingOptions.with_default_policies())

        self._etg_timer = self.create_timer(
            1.0 / self.settings.energy_to_go.publish_rate_hz, self._on_energy_timer)
        self._diag_timer = self.create_timer(DIAGNOSTICS_PERIOD_S, self._on_diagnostics_timer)
        self._reset_service = self.create_service(Trigger, '~/reset_trip', self._on_reset_trip)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._jump_handle = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-1),
                          on_clock_change=True),
            post_callback=self._on_clock_jump)
        self._log_configuration(params_path)

    def _declare_and_read_parameters(self, params_files: Sequence[Path],
                                     from_command_line: set[str]) -> ParamsFile:
        """Declare every :data:`PARAMS` entry with its descriptor; validate what the node got.

        Rule (pinned in ``test/test_node_inprocess.py``): an override for a name that is not in
        :data:`PARAMS` (and not a client-library parameter such as ``use_sim_time``) is refused
        by name, although rclpy itself would ignore it silently; types follow Jazzy (a double
        refuses an integer).

        File parameters (``route_file``, ``powertrain.loss_map_file``) given relative are made
        absolute against the folder of the parameters file that set them (the CWD when set
        with ``-p`` or not at all), so that a launch file's extra generated parameters file
        does not move them.
        """
        given = {name: param.value for name, param in self._parameter_overrides.items()
                 if not is_ros_parameter(name)}
        sections = FileSections.read(params_files, self.get_fully_qualified_name())
        self.params_file_sections = sections
        unknown = [name for name in given if name not in PARAMS_BY_NAME]
        # A shared fleet file (/**:) may hold keys of other nodes: warn, do not refuse. Under
        # this node's own name (or on the command line) an unknown key is a typo: refused.
        for name in sections.shared_only(n for n in unknown if n not in from_command_line):
            del given[name]
            self.get_logger().warn(f'{name}: unknown parameter in a shared section (/**) of the '
                                   f'parameters file: ignored (another node may use it)')
        try:
            validate_params(given)  # names the first unknown / missing / mistyped / out of range
        except ParamError as err:
            if 'required parameter is missing' in str(err):
                raise ParamError(f'{err}{sections.mismatch_hint()}') from err
            raise
        for spec in PARAMS:
            value = given.get(spec.name, spec.default)
            try:
                self.declare_parameter(spec.name, value, descriptor_for(spec))
            except (InvalidParameterTypeException, InvalidParameterValueException,
                    ParameterUninitializedException, ParameterException) as err:
                raise ParamError(f'{spec.name}: {err}') from err
        got = {spec.name: self.get_parameter(spec.name).value for spec in PARAMS}
        values = validate_params(got)
        cwd = Path.cwd()
        folders = file_param_folders(params_files, FILE_PARAMETERS, self.get_name(),
                                     self.get_fully_qualified_name())
        for name in FILE_PARAMETERS:
            value = values[name]
            if value and not Path(os.path.expanduser(value)).is_absolute():
                base = cwd if name in from_command_line else folders.get(name, cwd)
                values[name] = str(base / value)
        base_dir = params_files[-1].resolve().parent if params_files else cwd
        return ParamsFile(values=values, base_dir=base_dir,
                          path=params_files[-1] if params_files else None)

    # ---- rclpy's parameter refusals, with the parameter's name -----------------------------
    def _check_undeclared_parameters(self, parameter_list: list[Parameter]) -> None:
        """Refuse unknown names by name (``~/set_parameters`` returns this as the reason).

        rclpy (Jazzy) raises with an empty list: its generator of undeclared names is used up
        by ``any()`` before the list is made ("undeclared parameter(s): []").
        """
        unknown = [p.name for p in parameter_list
                   if isinstance(p, Parameter) and p.name not in self._parameters]
        if unknown and not self._allow_undeclared_parameters:
            raise ParameterNotDeclaredException(unknown)
        super()._check_undeclared_parameters(parameter_list)

    def _apply_descriptor(self, parameter: Parameter, descriptor: ParameterDescriptor | None
                          = None, check_read_only: bool = True) -> SetParametersResult:
        """rclpy's descriptor check (type, range), its refusal prefixed with the name.

        rclpy's "Wrong parameter type, expected 'Type.DOUBLE' got 'Type.INTEGER'" names no
        parameter; every refusal of the node starts with ``<name>: ``.
        """
        result = super()._apply_descriptor(parameter, descriptor, check_read_only)
        if not result.successful and not result.reason.startswith(f'{parameter.name}: '):
            result.reason = f'{parameter.name}: {result.reason}'
        return result

    @property
    def params(self) -> ParamsFile:
        """The parameters as dotted names (a view of :attr:`settings`)."""
        return self.settings.params_file()

    def _log_configuration(self, params_path: Path | None) -> None:
        s = self.settings
        est = self.live.estimator
        route = getattr(est, 'route', None)
        loss_map = s.powertrain.loss_map_path
        sim = self.get_parameter('use_sim_time').value
        route_text = (f'route {s.route.route_path} ({route.length_m:.0f} m, '
                      f'{len(route.stops[0])} stops)' if route is not None else 'no route')
        powertrain = (f'loss map {loss_map}' if loss_map is not None else
                      f'constant efficiencies drive {s.powertrain.drive_efficiency:g} '
                      f'regen {s.powertrain.regen_efficiency:g}')
        v = s.vehicle
        self.get_logger().info(
            f'configuration: vehicle_id {self.vehicle_id}; params file '
            f'{params_path or "(none)"}; mass '
            f'{v.mass_kg:g} kg, A_f {v.frontal_area_m2:g} m^2, '
            f'C_d {v.drag_coefficient:g}, f_r '
            f'{v.rolling_resistance_coefficient:g}; {powertrain}; {route_text}; '
            f'use_sim_time {sim}; inputs {self.resolve_topic_name("velocity")}, '
            f'{self.resolve_topic_name("powertrain/dc_power")}')
        if route is None:
            self.get_logger().warn('route_file is empty: no energy_to_go or soc_at_route_end '
                                   'will be published')

    # ---- helpers --------------------------------------------------------------------------
    def now_s(self) -> float:
        """The node clock (ROS time with ``use_sim_time``) in float seconds."""
        return conv.time_to_s(self.get_clock().now().nanoseconds)

    def _receiver_now_s(self) -> float | None:
        """The node clock for the future-stamp check of every stamped input; None under sim
        time, which a fast player's messages run ahead of (``estimator.max_future_s``)."""
        return None if getattr(self.get_clock(), 'ros_time_is_active', False) else self.now_s()

    def _sample_time_s(self, stamp: Any) -> float:
        return self.now_s() if conv.stamp_is_zero(stamp) else conv.stamp_to_s(stamp)

    def _throttled(self, key: str) -> bool:
        """True if a log line of kind ``key`` may be written now (cheap: rclpy's own
        ``throttle_duration_sec`` costs ~0.2 ms per call, too much per rejected sample)."""
        wall = time.monotonic()
        if wall - self._last_log_wall_s.get(key, -math.inf) < SAMPLE_LOG_THROTTLE_S:
            return False
        self._last_log_wall_s[key] = wall
        return True

    def _callback_failed(self, where: str, err: BaseException) -> None:
        self.callback_errors += 1
        if self._throttled('error ' + where):
            self.get_logger().error(f'{where} callback failed ({type(err).__name__}: {err}); '
                                    f'sample dropped, node keeps running')

    def _rejected(self, what: str) -> None:
        if self._throttled('rejected ' + what):
            reason = self.live.estimator.counters.last_reject_reason
            self.get_logger().warn(f'{what} sample rejected: {reason} (repeats are counted in '
                                   f'/diagnostics, logged at most every '
                                   f'{SAMPLE_LOG_THROTTLE_S:g} s)')

    # ---- input callbacks ------------------------------------------------------------------
    def _on_velocity(self, msg: TwistStamped) -> None:
        try:
            self._velocity_sample(self._sample_time_s(msg.header.stamp), msg.twist.linear.x)
        except Exception as err:  # noqa: BLE001 - a callback never raises
            self._callback_failed('velocity', err)

    def _on_odometry(self, msg: Odometry) -> None:
        try:
            self._velocity_sample(self._sample_time_s(msg.header.stamp),
                                  conv.odometry_speed_mps(msg))
        except Exception as err:  # noqa: BLE001 - a callback never raises
            self._callback_failed('velocity', err)

    def _velocity_sample(self, t_s: float, speed_mps: float) -> None:
        """One speed sample, from either velocity input: predict and publish, or count it."""
        result = self.live.on_velocity(t_s, speed_mps, now_s=self._receiver_now_s())
        if result is None:
            self._rejected('velocity')
            return
        self._power_msg.data = float(result.predicted_power_w)
        self._pub_power.publish(self._power_msg)

    def _on_power(self, msg: Float64) -> None:
        try:
            now_ns = self.get_clock().now().nanoseconds
            if now_ns == 0:  # use_sim_time and no /clock yet: the sample has no time
                if not self._waiting_for_clock_logged:
                    self._waiting_for_clock_logged = True
                    self.get_logger().warn('dc_power received before /clock: ignored until '
                                           'the simulated clock runs')
                return
            t_s = self._power_clock.stamp(conv.time_to_s(now_ns))
            if not self.live.on_power(t_s, float(msg.data)):
                self._rejected('dc_power')
        except Exception as err:  # noqa: BLE001
            self._callback_failed('dc_power', err)

    def _on_temperature(self, msg: Temperature) -> None:
        try:
            self.live.on_temperature(self._sample_time_s(msg.header.stamp),
                                     conv.temperature_c(msg), now_s=self._receiver_now_s())
        except Exception as err:  # noqa: BLE001
            self._callback_failed('temperature', err)

    def _on_pressure(self, msg: FluidPressure) -> None:
        try:
            self.live.on_pressure(self._sample_time_s(msg.header.stamp), conv.pressure_pa(msg),
                                  now_s=self._receiver_now_s())
        except Exception as err:  # noqa: BLE001
            self._callback_failed('pressure', err)

    def _on_humidity(self, msg: RelativeHumidity) -> None:
        try:
            self.live.on_humidity(self._sample_time_s(msg.header.stamp),
                                  conv.relative_humidity(msg), now_s=self._receiver_now_s())
        except Exception as err:  # noqa: BLE001
            self._callback_failed('humidity', err)

    def _on_battery(self, msg: BatteryState) -> None:
        try:
            t_s, now_s = self._sample_time_s(msg.header.stamp), self._receiver_now_s()
            if (not self.live.on_battery(t_s, *conv.battery_fields(msg), now_s=now_s)
                    and self._throttled('battery')):
                self.get_logger().warn(
                    f'battery sample unusable: {self.live.estimator.counters.last_reject_reason}')
            if self._power_from_battery:  # after the state of charge: its reason is the last
                power_w = conv.battery_dc_power_w(msg)
                if not self.live.on_power(t_s, math.nan if power_w is None else power_w,
                                          now_s=now_s):
                    self._rejected('dc_power')
        except Exception as err:  # noqa: BLE001
            self._callback_failed('battery', err)

    # ---- run-time control -----------------------------------------------------------------
    def _on_reset_trip(self, request: Any, response: Any) -> Any:
        """``~/reset_trip``: a new trip (energies, position, trip-specific estimates)."""
        try:
            self.live.reset_trip()
            self._power_clock.reset()
            response.success = True
            response.message = f'new trip started (trip {self.live.trips_started})'
            self.get_logger().info(response.message)
        except Exception as err:  # noqa: BLE001 - a callback never raises
            self._callback_failed('reset_trip', err)
            response.success = False
            response.message = f'reset failed: {type(err).__name__}: {err}'
        return response

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """Apply run-time parameters; refuse start-up ones (and bad values) with the reason.

        All or nothing: everything is checked (and a new route loaded) before anything is
        applied, so a refused list leaves the node as it was.
        """
        try:
            changes: dict[str, Any] = {}
            for param in parameters:
                name = param.name
                if is_ros_parameter(name):
                    continue
                spec = PARAMS_BY_NAME.get(name)
                if spec is None:
                    return SetParametersResult(successful=False,
                                               reason=f'{name}: unknown parameter')
                if spec.read_only:
                    return SetParametersResult(successful=False, reason=refusal_reason(name))
                try:
                    changes[name] = validate_params({**self.settings.values,
                                                     name: param.value})[name]
                except ParamError as err:
                    return SetParametersResult(successful=False, reason=str(err))
            route_change: tuple[Any, str] | None = None
            if 'route_file' in changes:
                loaded = self._load_route(changes['route_file'])
                if isinstance(loaded, str):
                    return SetParametersResult(successful=False, reason=loaded)
                route_change = loaded
            self._apply(changes, route_change)
            return SetParametersResult(successful=True)
        except Exception as err:  # noqa: BLE001 - a callback never raises
            self._callback_failed('set parameters', err)
            return SetParametersResult(successful=False,
                                       reason=f'internal error: {type(err).__name__}: {err}')

    def _load_route(self, value: str) -> tuple[Any, str] | str:
        """(route or None, resolved path) for a new ``route_file``, or the refusal reason."""
        from busenergy_ros.core.route import Route

        if not value:
            return (None, '')
        path = Path(os.path.expanduser(value))
        if not path.is_absolute():
            path = self.settings.base_dir / path
        try:
            route = Route.from_csv(path, self.settings.route.grade_smoothing_m)
        except (RouteError, OSError, ValueError) as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            return f'route_file: {first}; the old route stays'
        return (route, str(path))

    def _apply(self, changes: dict[str, Any], route_change: tuple[Any, str] | None) -> None:
        from busenergy_ros.core.energy_to_go import ProfileSettings

        live = self.live
        # A new Settings (dataclasses.replace); the loaded loss map stays, a new route is set.
        settings = self.settings.with_values(changes)
        if route_change is not None:
            route, path = route_change
            settings = settings.with_route(route, Path(path) if path else None)
        self.settings = settings
        etg = settings.energy_to_go
        if 'vehicle_id' in changes:
            self.vehicle_id = changes['vehicle_id'] or self.get_fully_qualified_name()
        if 'powertrain.aux_power_w' in changes:
            live.set_aux_power_w(changes['powertrain.aux_power_w'])
        if 'adaptation.enabled' in changes:
            live.set_adaptation_enabled(changes['adaptation.enabled'])
        if route_change is not None:
            live.set_route(route_change[0], route_change[1])
        if any(name in changes for name in ('energy_to_go.accel_mps2', 'energy_to_go.decel_mps2',
                                            'energy_to_go.step_m',
                                            'energy_to_go.stop_dwell_scale')):
            live.set_profile_settings(ProfileSettings.from_settings(etg))
        live.recompute_period_s = etg.recompute_period_s
        live.model_error_pct = etg.model_error_pct
        live.observed_prior_fraction = etg.observed_ratio_prior_fraction
        live.stale_timeout_s = settings.diagnostics.stale_timeout_s
        live.window_s = settings.diagnostics.window_s
        usable = settings.battery.usable_energy_kwh
        live.usable_energy_j = usable * J_PER_KWH if usable > 0.0 else None
        live.settings = settings
        if 'energy_to_go.publish_rate_hz' in changes:
            self.destroy_timer(self._etg_timer)
            self._etg_timer = self.create_timer(1.0 / etg.publish_rate_hz,
                                                self._on_energy_timer)
        for name, value in changes.items():
            self.get_logger().info(f'parameter {name} set to {value!r} at run time')

    # ---- clock ----------------------------------------------------------------------------
    def _on_clock_jump(self, jump: TimeJump) -> None:
        try:
            if jump.clock_change in (ClockChange.ROS_TIME_ACTIVATED,
                                     ClockChange.ROS_TIME_DEACTIVATED):
                est = self.live.estimator
                if est.t_last_s is None and est.power_t_last_s is None:
                    return  # nothing to reset (start-up with use_sim_time)
                reason = f'clock source changed ({jump.clock_change.name})'
            elif jump.delta.nanoseconds < 0:
                reason = (f'time went backwards by {-jump.delta.nanoseconds * 1e-9:.3f} s '
                          f'(looped bag?)')
            else:
                return
            self.clock_resets += 1
            self.live.reset(reason)
            self._power_clock.reset()
            self.get_logger().warn(f'{reason}: trip state reset')
        except Exception as err:  # noqa: BLE001
            self._callback_failed('clock jump', err)

    # ---- timers ---------------------------------------------------------------------------
    def _on_energy_timer(self) -> None:
        try:
            self.live.maybe_recompute(self.now_s())
            etg = self.live.energy_to_go_j()
            if _finite(etg):
                self._pub_etg.publish(Float64(data=float(etg)))  # type: ignore[arg-type]
            band = self.live.energy_to_go_band_j()
            if band is not None and all(_finite(x) for x in band):
                self._pub_band.publish(Float64MultiArray(data=[float(band[0]), float(band[1])]))
            soc = self.live.soc_at_route_end()
            if _finite(soc):
                self._pub_soc.publish(Float64(data=float(soc)))  # type: ignore[arg-type]
            soc_band = self.live.soc_at_route_end_band()
            if soc_band is not None and all(_finite(x) for x in soc_band):
                self._pub_soc_band.publish(Float64MultiArray(
                    data=[float(soc_band[0]), float(soc_band[1])]))
        except Exception as err:  # noqa: BLE001
            self._callback_failed('energy_to_go timer', err)

    def _on_diagnostics_timer(self) -> None:
        try:
            now = self.get_clock().now()
            now_s = conv.time_to_s(now.nanoseconds)
            records = self.live.task_statuses(now_s)
            fqn = self.get_fully_qualified_name()
            statuses = []
            for task, record in records.items():
                status = status_to_msg(record, task, hardware_id=self.vehicle_id,
                                       node_name=fqn)
                if task == 'estimation':
                    self._add_node_health(status, now_s)
                statuses.append(status)
            self._pub_diag.publish(make_array(statuses, now.to_msg()))
            for status in statuses:
                self._log_status(status.name, int.from_bytes(status.level, 'little'),
                                 status.message)
        except Exception as err:  # noqa: BLE001
            self._callback_failed('diagnostics timer', err)

    def _add_node_health(self, status: Any, now_s: float) -> None:
        """Callback errors (ERROR while any happened in the window) and clock resets."""
        ticks = self._callback_error_ticks
        if ticks and now_s < ticks[-1][0]:
            ticks.clear()  # the node clock went backwards
        ticks.append((now_s, self.callback_errors))
        while len(ticks) > 1 and ticks[1][0] <= now_s - self.live.window_s:
            ticks.popleft()
        in_window = self.callback_errors - ticks[0][1]
        status.values.extend(_key_values({
            'callback_errors': str(self.callback_errors),
            'callback_errors_in_window': str(in_window),
            'clock_resets': str(self.clock_resets)}))
        if in_window > 0:
            was_ok = status.level[0] == 0
            status.level = bytes([max(status.level[0], 2)])
            reason = 'callback failed (see the node log)'
            status.message = reason if was_ok else f'{status.message}; {reason}'

    def _log_status(self, name: str, level: int, message: str) -> None:
        """Log a task's status when it changes, and a lasting non-OK one every WARN_REPEAT_S.

        One call site per severity: rclpy pins the severity of each call site and raises
        ValueError when one call site logs at two severities.
        """
        wall = time.monotonic()
        last = self._last_status.get(name)
        if last is not None and last[:2] == (level, message) and (
                level == 0 or wall - last[2] < WARN_REPEAT_S):
            return
        if last is None and level == 0:
            self._last_status[name] = (level, message, wall)
            return
        self._last_status[name] = (level, message, wall)
        if level == 0:
            self.get_logger().info(f'{name}: OK again ({message})')
        elif level == 2:
            self.get_logger().error(f'{name}: {message}')
        else:  # WARN and STALE
            self.get_logger().warn(f'{name}: {message}')


def _key_values(values: dict[str, str]) -> list[Any]:
    from diagnostic_msgs.msg import KeyValue
    return [KeyValue(key=k, value=v) for k, v in values.items()]


USAGE = ('usage: estimator [--help] [--ros-args --params-file FILE [-p NAME:=VALUE ...] '
         '[-r FROM:=TO ...]]\n'
         'The live energy estimator node (CONTRACT section 1); parameters as in '
         'config/estimator.yaml.')


def main(argv: Sequence[str] | None = None) -> int:
    """Run the node until SIGINT/SIGTERM; 0 on a clean stop, 2 on a bad configuration.

    Args:
        argv: Arguments without the program name (default ``sys.argv[1:]``).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    extra = strip_ros_args(args)
    if '-h' in extra or '--help' in extra:
        print(USAGE)
        return EXIT_OK
    if extra:
        print(f'estimator: unexpected argument {extra[0]!r} (ROS arguments go after '
              f'--ros-args)', file=sys.stderr)
        return EXIT_BAD_CONFIG
    from busenergy_ros.core.params import check_params_yaml
    for path in find_params_files(args):
        try:  # before rcl sees the file, so that its error is ours, in one line
            check_params_yaml(path)
        except ParamError as err:
            print(f'estimator: {err}', file=sys.stderr)
            return EXIT_BAD_CONFIG
    try:
        rclpy.init(args=[os.path.basename(sys.argv[0]) or 'estimator', *args])
    except Exception as err:  # noqa: BLE001 - bad --ros-args
        print(f'estimator: bad ROS arguments: {str(err).splitlines()[0]}', file=sys.stderr)
        return EXIT_BAD_CONFIG
    node: EstimatorNode | None = None
    code = EXIT_OK
    try:
        node = EstimatorNode(global_args=args)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (ParamError, RouteError, LossMapError) as err:
        message = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        print(f'estimator: {message}', file=sys.stderr)
        code = EXIT_BAD_CONFIG
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())

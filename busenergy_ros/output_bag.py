"""``replay --output-bag DIR``: one bag a dashboard (or ``ros2 bag play``) can use as it is.

The bag holds, under the node's topic names (CONTRACT section 2, absolute names):

- the trip's **inputs**, copied message by message from the source bag (same types, bytes and
  log times, same recorded QoS);
- ``/predicted_power`` (``std_msgs/Float64``, one per accepted speed sample, log time = the
  prediction's sample time);
- at 1 Hz of trip time: ``/energy_to_go`` and ``/soc_at_route_end`` (``std_msgs/Float64``),
  ``/energy_to_go_band`` (``std_msgs/Float64MultiArray`` ``[lower, upper]``) and
  ``/soc_at_route_end_band`` (with a battery state of charge) and
  ``/diagnostics`` (``diagnostic_msgs/DiagnosticArray``: the node's per-task statuses, named
  ``<node>: <task>``, ``hardware_id`` = ``vehicle_id``), computed by the same
  :class:`~busenergy_ros.core.live.LiveEstimator` the node runs.

Every output connection records the QoS the node offers (``offered_qos_profiles`` in
``metadata.yaml`` and in the MCAP channel metadata): reliable, keep last 10 for
``/predicted_power`` and ``/diagnostics``; reliable, **transient local**, keep last 1 for
``/energy_to_go``, ``/energy_to_go_band``, ``/soc_at_route_end`` and its band. ``ros2 bag play``
republishes each topic with its recorded QoS, so a late dashboard gets the latched energy to go
as it would from the node. The bag is written to a temporary sibling and renamed into place
(never half-written).
"""
from __future__ import annotations

import math
import shutil
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: The node's fully qualified name the statuses are named after (``replay`` has no node).
NODE_FQN = '/estimator'
PREDICTED_TOPIC = '/predicted_power'
ETG_TOPIC = '/energy_to_go'
BAND_TOPIC = '/energy_to_go_band'
SOC_TOPIC = '/soc_at_route_end'
SOC_BAND_TOPIC = '/soc_at_route_end_band'
DIAGNOSTICS_TOPIC = '/diagnostics'
INPUT_TOPICS = ('/velocity', '/powertrain/dc_power', '/weather/temperature',
                '/weather/pressure', '/weather/humidity', '/battery')


def _qos(depth: int, transient_local: bool) -> Any:
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)
    # rosbag2 writes "infinite" durations as the largest (sec, nsec) pair it knows.
    infinite = QosTime(sec=9223372036, nsec=854775807)
    return Qos(history=QosHistory.KEEP_LAST, depth=depth, reliability=QosReliability.RELIABLE,
               durability=(QosDurability.TRANSIENT_LOCAL if transient_local
                           else QosDurability.VOLATILE),
               deadline=infinite, lifespan=infinite, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=infinite,
               avoid_ros_namespace_conventions=False)


#: Topic -> (type, depth, transient local): the QoS the node offers (``node/estimator_node``).
OUTPUT_TOPICS: dict[str, tuple[str, int, bool]] = {
    PREDICTED_TOPIC: ('std_msgs/msg/Float64', 10, False),
    ETG_TOPIC: ('std_msgs/msg/Float64', 1, True),
    BAND_TOPIC: ('std_msgs/msg/Float64MultiArray', 1, True),
    SOC_TOPIC: ('std_msgs/msg/Float64', 1, True),
    SOC_BAND_TOPIC: ('std_msgs/msg/Float64MultiArray', 1, True),
    DIAGNOSTICS_TOPIC: ('diagnostic_msgs/msg/DiagnosticArray', 10, False),
}


@dataclass
class TickRecorder:
    """Collects the 1 Hz outputs of a replay (``run_replay(..., on_tick=recorder)``).

    Args:
        live: The replay's estimator.
        battery: ``(t_s, soc)`` samples of the trip's ``battery`` topic, fed up to each tick
            (``run_replay`` itself does not read the battery).
        hardware_id: ``hardware_id`` of the statuses (``vehicle_id``, or the node name).
    """

    live: Any
    battery: tuple[list[float], list[float]] = ([], [])
    hardware_id: str = NODE_FQN
    etg: list[tuple[float, float]] = field(default_factory=list)
    band: list[tuple[float, float, float]] = field(default_factory=list)
    soc: list[tuple[float, float]] = field(default_factory=list)
    soc_band: list[tuple[float, float, float]] = field(default_factory=list)
    statuses: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    _next_battery: int = 0

    def __call__(self, t_s: float) -> None:
        """Record the outputs at trip time ``t_s`` [s] (the node's 1 Hz timers)."""
        live = self.live
        bt, bsoc = self.battery
        while self._next_battery < len(bt) and bt[self._next_battery] <= t_s:
            k = self._next_battery
            live.on_battery(bt[k], bsoc[k], None, None, None)
            self._next_battery += 1
        etg = live.energy_to_go_j()
        if etg is not None and math.isfinite(etg):
            self.etg.append((t_s, float(etg)))
        band = live.energy_to_go_band_j()
        if band is not None and all(math.isfinite(x) for x in band):
            self.band.append((t_s, float(band[0]), float(band[1])))
        soc = live.soc_at_route_end()
        if soc is not None and math.isfinite(soc):
            self.soc.append((t_s, float(soc)))
        soc_band = live.soc_at_route_end_band()
        if soc_band is not None and all(math.isfinite(x) for x in soc_band):
            self.soc_band.append((t_s, float(soc_band[0]), float(soc_band[1])))
        self.statuses.append((t_s, live.task_statuses(t_s)))


def _serialize(store: Any, msgtype: str, **fields: Any) -> bytes:
    return bytes(store.serialize_cdr(store.types[msgtype](**fields), msgtype))


def _stamp(store: Any, t_ns: int) -> Any:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return store.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec)


def _float64(store: Any, value: float) -> bytes:
    return _serialize(store, 'std_msgs/msg/Float64', data=float(value))


def _band(store: Any, lower: float, upper: float) -> bytes:
    import numpy as np
    layout = store.types['std_msgs/msg/MultiArrayLayout'](dim=[], data_offset=0)
    return _serialize(store, 'std_msgs/msg/Float64MultiArray', layout=layout,
                      data=np.array([lower, upper], dtype=np.float64))


def _diagnostics(store: Any, t_ns: int, records: Mapping[str, Any], hardware_id: str) -> bytes:
    status_t = store.types['diagnostic_msgs/msg/DiagnosticStatus']
    kv_t = store.types['diagnostic_msgs/msg/KeyValue']
    header = store.types['std_msgs/msg/Header'](stamp=_stamp(store, t_ns), frame_id='')
    statuses = [status_t(level=max(0, min(3, int(rec.level))), name=f'{NODE_FQN}: {task}',
                         message=rec.message, hardware_id=hardware_id,
                         values=[kv_t(key=str(k), value=str(v)) for k, v in rec.values.items()])
                for task, rec in records.items()]
    return _serialize(store, 'diagnostic_msgs/msg/DiagnosticArray', header=header,
                      status=statuses)


def write_output_bag(path: str | Path, source_bag: str | Path, t0_ns: int,
                     predicted: tuple[Any, Any], ticks: TickRecorder,
                     custom_data: Mapping[str, str] | None = None,
                     progress: Callable[[float], None] | None = None) -> None:
    """Write the replay's output bag (see module docstring); replaces ``path`` when complete.

    Args:
        path: Output rosbag2 directory.
        source_bag: The replayed bag (its input topics are copied).
        t0_ns: Time origin of the replay's times [ns since the epoch].
        predicted: ``(t_s, predicted_w)`` arrays of ``/predicted_power``.
        ticks: The 1 Hz outputs.
        custom_data: ``metadata.yaml`` ``custom_data`` to keep (e.g. the SYNTHETIC marker).

    Raises:
        busenergy_ros.bagio.BagError: the source bag cannot be read (the message names it).
        OSError, ValueError: the bag cannot be written.

    Either way the target is left as it was.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
    from rosbags.typesys import Stores, get_typestore

    from busenergy_ros.bagio import raw_messages

    store = get_typestore(Stores.ROS2_JAZZY)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmpdir = Path(tempfile.mkdtemp(prefix=f'.{out.name}.', suffix='.tmp', dir=out.parent))
    tmp = tmpdir / 'bag'

    def ns(t_s: float) -> int:
        return int(t0_ns) + int(round(float(t_s) * 1e9))

    streams: list[tuple[int, int, str, bytes]] = []  # (log ns, order, topic, payload)
    t_pred, p_pred = predicted
    for t_s, p_w in zip(list(t_pred), list(p_pred), strict=True):
        streams.append((ns(t_s), 1, PREDICTED_TOPIC, _float64(store, p_w)))
    for t_s, e in ticks.etg:
        streams.append((ns(t_s), 2, ETG_TOPIC, _float64(store, e)))
    for t_s, lo, hi in ticks.band:
        streams.append((ns(t_s), 3, BAND_TOPIC, _band(store, lo, hi)))
    for t_s, soc in ticks.soc:
        streams.append((ns(t_s), 4, SOC_TOPIC, _float64(store, soc)))
    for t_s, lo, hi in ticks.soc_band:
        streams.append((ns(t_s), 4, SOC_BAND_TOPIC, _band(store, lo, hi)))
    for t_s, records in ticks.statuses:
        streams.append((ns(t_s), 5, DIAGNOSTICS_TOPIC,
                        _diagnostics(store, ns(t_s), records, ticks.hardware_id)))
    streams.sort(key=lambda s: (s[0], s[1]))
    try:
        # A fault of the source bag is named as the source's (rosbags reads every byte of it
        # here; the replay's own reader may have skipped a bad one), the writer's as the output's.
        with raw_messages(source_bag, INPUT_TOPICS) as (inputs, copied), \
                Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            for key, value in (custom_data or {}).items():
                writer.set_custom_data(key, value)
            conns: dict[int | str, Any] = {}
            for c in inputs:
                conns[c.id] = writer.add_connection(c.topic, c.msgtype, typestore=store,
                                                    offered_qos_profiles=c.offered_qos_profiles)
            for topic, (msgtype, depth, latched) in OUTPUT_TOPICS.items():
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store,
                                                     offered_qos_profiles=[_qos(depth, latched)])
            # Merge the copied inputs (in log order) with the outputs (in log order).
            k = 0
            for conn_id, t_ns, raw in copied:
                while k < len(streams) and streams[k][0] < t_ns:
                    writer.write(conns[streams[k][2]], streams[k][0], streams[k][3])
                    k += 1
                writer.write(conns[conn_id], t_ns, raw)
            for log_ns, _, topic, payload in streams[k:]:
                writer.write(conns[topic], log_ns, payload)
        if out.exists():
            out.rename(tmpdir / 'old')
        tmp.rename(out)
    except WriterError as err:
        raise ValueError(str(err)) from err
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)

"""Reading and writing rosbag2 trip bags with ``rosbags`` (no rclpy).

A *trip bag* (CONTRACT section 2) is a rosbag2 directory (MCAP by default, SQLite3 readable
too) holding the input topics of the estimator under absolute names:

=========================  =====================================
topic                      type
=========================  =====================================
``/velocity``              ``geometry_msgs/msg/TwistStamped``
``/powertrain/dc_power``   ``std_msgs/msg/Float64``
``/weather/temperature``   ``sensor_msgs/msg/Temperature``
``/weather/pressure``      ``sensor_msgs/msg/FluidPressure``
``/weather/humidity``      ``sensor_msgs/msg/RelativeHumidity``
``/battery`` (optional)    ``sensor_msgs/msg/BatteryState``
=========================  =====================================

Other topics are ignored. Times in :class:`TripData` are float seconds relative to
``t0_ns``, the log time of the first message in the bag. The velocity sample time is its
``header.stamp``; a ``Float64`` sample's time is its log time (CONTRACT section 2); the
weather and battery messages use ``header.stamp`` when it is nonzero, else the log time.

For speed, the little-endian CDR of the five known message types is decoded by hand
(``struct``); big-endian payloads fall back to ``typestore.deserialize_cdr``. A test checks
the hand decoder against rosbags' deserializer.

Writers go through ``rosbags.rosbag2.Writer(..., version=9, storage_plugin=MCAP)`` into a
temporary sibling directory which is renamed into place only when complete, so no
half-written bag is ever left behind.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import struct
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import numpy.typing as npt

from busenergy_ros import cdr, mcapbulk, tempfiles

if TYPE_CHECKING:  # rosbags is imported where it is used: a plain MCAP bag never needs it
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import Connection
    from rosbags.typesys.store import Typestore

FloatArray = npt.NDArray[np.float64]

VELOCITY_TOPIC = '/velocity'
# rosbag2 metadata custom_data key set on every bag the synthetic generator writes.
SYNTHETIC_KEY = 'busenergy_ros.synthetic'
POWER_TOPIC = '/powertrain/dc_power'
TEMPERATURE_TOPIC = '/weather/temperature'
PRESSURE_TOPIC = '/weather/pressure'
HUMIDITY_TOPIC = '/weather/humidity'
BATTERY_TOPIC = '/battery'

TWIST_STAMPED = 'geometry_msgs/msg/TwistStamped'
FLOAT64 = 'std_msgs/msg/Float64'
TEMPERATURE = 'sensor_msgs/msg/Temperature'
FLUID_PRESSURE = 'sensor_msgs/msg/FluidPressure'
RELATIVE_HUMIDITY = 'sensor_msgs/msg/RelativeHumidity'
BATTERY_STATE = 'sensor_msgs/msg/BatteryState'

#: Input topics of a trip bag and the message type each must have.
INPUT_TOPICS: dict[str, str] = {
    VELOCITY_TOPIC: TWIST_STAMPED,
    POWER_TOPIC: FLOAT64,
    TEMPERATURE_TOPIC: TEMPERATURE,
    PRESSURE_TOPIC: FLUID_PRESSURE,
    HUMIDITY_TOPIC: RELATIVE_HUMIDITY,
    BATTERY_TOPIC: BATTERY_STATE,
}

VELOCITY_FRAME_ID = 'base_link'
WEATHER_FRAME_ID = 'weather_station'

_F64 = struct.Struct('<d')

_TYPESTORE: Typestore | None = None


def _bad_data_errors() -> tuple[type[BaseException], ...]:
    """What a broken, truncated or foreign bag makes the readers raise: the reading libraries'
    own errors, I/O errors, and our hand decoder's (cdr.CdrError; struct.error on a short
    payload). A function, so that rosbags is imported only by the paths that use it.

    The SQLite3 storage's errors too: rosbags reads SQLite3 bags with apsw when it is installed
    (``apsw.CorruptError: database disk image is malformed`` on a damaged .db3 was a traceback).
    """
    import sqlite3

    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag2 import ReaderError
    from rosbags.serde import SerdeError
    storage: tuple[type[BaseException], ...] = (sqlite3.Error,)
    try:
        import apsw  # type: ignore[import-not-found,unused-ignore]
        storage += (apsw.Error,)
    except ImportError:
        pass
    return (AnyReaderError, ReaderError, SerdeError, OSError, EOFError, struct.error,
            UnicodeDecodeError, cdr.CdrError, *storage)


# Built-in errors that mean bad data only when a reading library raised them (rosbags' MCAP and
# SQLite readers and deserializers index, unpack and assert on the file's bytes; a corrupt length
# field makes them read an impossible size: OverflowError, MemoryError). Raised by our own code
# they are program bugs and propagate as such (a traceback, exit 1), never as "corrupt".
_LIBRARY_ERRORS = (ValueError, KeyError, IndexError, AssertionError, TypeError, AttributeError,
                   OverflowError, MemoryError)
_READING_LIBRARIES = frozenset({'rosbags', 'mcap', 'ruamel', 'yaml', 'sqlite3', 'zstandard',
                                'lz4'})


class BagError(Exception):
    """A bag cannot be read or written; the message names the problem in one line."""


def typestore() -> Typestore:
    """Return the shared ROS 2 Jazzy typestore (created once)."""
    global _TYPESTORE  # noqa: PLW0603
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def _empty() -> FloatArray:
    return np.zeros(0, dtype=np.float64)


@dataclass
class TripData:
    """Input signals of one trip, as float64 arrays; times in s relative to ``t0_ns``.

    Arrays keep the order in which the messages were logged (not re-sorted), so a consumer
    can see stamps going backwards. Any signal whose topic is absent is an empty array.

    Attributes:
        velocity_t_s: Velocity sample times (``header.stamp``) [s].
        velocity_mps: Longitudinal speed ``twist.linear.x`` [m/s].
        power_t_s: DC power sample times (log time) [s].
        power_w: Measured DC power, positive = drawn from the battery [W].
        temperature_t_s: Temperature sample times [s].
        temperature_c: Ambient temperature [degC].
        pressure_t_s: Pressure sample times [s].
        pressure_pa: Ambient static pressure [Pa].
        humidity_t_s: Humidity sample times [s].
        humidity_rel: Relative humidity [0..1].
        t0_ns: Log time of the first message of the bag [ns since the epoch].
        has_power: Whether ``/powertrain/dc_power`` holds at least one message.
        path: The bag path read ('' for data not read from a bag).
        topics: Topic name -> message type for every topic found in the bag.
        battery_t_s: Battery state sample times [s] (optional topic ``/battery``).
        battery_soc: ``BatteryState.percentage`` [0..1] (NaN where not reported).
        velocity_log_t_s: Log times of the velocity messages [s] (the replay feeds inputs
            in log-time order).
        custom_data: rosbag2 ``metadata.yaml`` ``custom_data`` (e.g. the synthetic marker).
    """

    velocity_t_s: FloatArray
    velocity_mps: FloatArray
    power_t_s: FloatArray = field(default_factory=_empty)
    power_w: FloatArray = field(default_factory=_empty)
    temperature_t_s: FloatArray = field(default_factory=_empty)
    temperature_c: FloatArray = field(default_factory=_empty)
    pressure_t_s: FloatArray = field(default_factory=_empty)
    pressure_pa: FloatArray = field(default_factory=_empty)
    humidity_t_s: FloatArray = field(default_factory=_empty)
    humidity_rel: FloatArray = field(default_factory=_empty)
    t0_ns: int = 0
    has_power: bool = False
    path: str = ''
    topics: dict[str, str] = field(default_factory=dict)
    battery_t_s: FloatArray = field(default_factory=_empty)
    battery_soc: FloatArray = field(default_factory=_empty)
    velocity_log_t_s: FloatArray = field(default_factory=_empty)
    custom_data: dict[str, str] = field(default_factory=dict)

    @property
    def synthetic(self) -> bool:
        """True when the bag's metadata marks it as generated (``busenergy_ros.synthetic``)."""
        return self.custom_data.get(SYNTHETIC_KEY, '').lower() == 'true'

    @property
    def duration_s(self) -> float:
        """Time span of the velocity samples [s] (0 for fewer than two)."""
        if self.velocity_t_s.size < 2:
            return 0.0
        return float(self.velocity_t_s[-1] - self.velocity_t_s[0])


# --------------------------------------------------------------------------------------------
# Hand-written CDR (little-endian) for the known types
# --------------------------------------------------------------------------------------------

# The CDR of the message types lives in busenergy_ros.cdr.
decode_header_and_first_f64 = cdr.decode_header_and_first_f64


def encode_twist_stamped(stamp_ns: int, speed_mps: float,
                         frame_id: str = VELOCITY_FRAME_ID) -> bytes:
    """Serialize ``geometry_msgs/msg/TwistStamped`` with ``linear.x`` = speed, rest 0."""
    return cdr.encode_twist_stamped(stamp_ns, speed_mps, frame_id)


def encode_scalar_with_variance(stamp_ns: int, value: float, frame_id: str = WEATHER_FRAME_ID,
                                variance: float = 0.0) -> bytes:
    """Serialize a Temperature / FluidPressure / RelativeHumidity message (same layout)."""
    return cdr.encode_scalar_with_variance(stamp_ns, value, frame_id, variance)


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

def _check_path(path: Path) -> None:
    if not path.exists():
        raise BagError(f'{path}: no such bag (path does not exist)')
    if path.is_dir() and not (path / 'metadata.yaml').exists():
        raise BagError(f'{path}: not a rosbag2 directory (no metadata.yaml)')


def _input_connections(reader: AnyReader, path: Path) -> list[Connection]:
    """Known input connections; raise BagError on a known topic with an unexpected type."""
    conns = []
    for conn in reader.connections:
        expected = INPUT_TOPICS.get(conn.topic)
        if expected is None:
            continue
        if conn.msgtype != expected:
            raise BagError(f'{path}: topic {conn.topic} must be {expected}, '
                           f'found {conn.msgtype}')
        conns.append(conn)
    return conns


def _raised_by_library(err: BaseException) -> bool:
    """True if the innermost frame of ``err``'s traceback is in a reading library."""
    tb = err.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    module = str(tb.tb_frame.f_globals.get('__name__', ''))
    return module.partition('.')[0] in _READING_LIBRARIES


@contextlib.contextmanager
def _reading(bag: Path) -> Iterator[AnyReader]:
    """Open ``bag`` with rosbags, and map what bad data makes the reading raise to BagError.

    The one open/check/error-mapping path of the readers: errors of the data (see
    :func:`_bad_data_errors`, :data:`_LIBRARY_ERRORS`) become one-line BagErrors that name the
    bag; a BagError raised in the body passes unchanged; anything else (a bug) propagates.
    """
    from rosbags.highlevel import AnyReader
    with _bad_data_as_bag_error(bag):
        reader = AnyReader([bag], default_typestore=typestore())
        with reader:
            yield reader


@contextlib.contextmanager
def _bad_data_as_bag_error(bag: Path) -> Iterator[None]:
    """Map what bad data makes the reading raise in the body to a one-line BagError naming
    ``bag`` (:func:`_bad_data_errors`; :data:`_LIBRARY_ERRORS` only when a reading library
    raised them); a BagError passes unchanged, anything else propagates."""
    try:
        yield
    except BagError:
        raise
    except _bad_data_errors() as err:
        raise BagError(f'{bag}: unreadable, corrupt or truncated bag '
                       f'({type(err).__name__}: {err})') from err
    except _LIBRARY_ERRORS as err:
        if not _raised_by_library(err):
            raise
        raise BagError(f'{bag}: unreadable, corrupt or truncated bag '
                       f'({type(err).__name__}: {err})') from err


def _stamp_or_log(sec: int, nsec: int, log_ns: int) -> int:
    return sec * 1_000_000_000 + nsec if (sec or nsec) else log_ns


@dataclass
class _Bulk:
    """A plain MCAP rosbag2 directory read in bulk (see :mod:`busenergy_ros.mcapbulk`)."""

    start_ns: int
    message_count: int
    types: dict[str, str]
    channels: dict[str, mcapbulk.ChannelMessages]
    custom_data: dict[str, str]


def _bulk_read(bag: Path, topics: set[str]) -> _Bulk | None:
    """The metadata and every message of ``topics`` of a one-file, uncompressed-container MCAP
    rosbag2 directory, read in bulk; None for anything else (rosbags reads it then)."""
    if not bag.is_dir():
        return None
    import yaml
    try:
        doc = _load_yaml((bag / 'metadata.yaml').read_text(encoding='utf-8'))
        info = doc['rosbag2_bagfile_information']
        if (info.get('storage_identifier') != 'mcap' or info.get('compression_format')
                or info.get('compression_mode')):
            return None
        files = info['relative_file_paths']
        if not isinstance(files, list) or len(files) != 1:
            return None
        start_ns = int(info['starting_time']['nanoseconds_since_epoch'])
        count = int(info['message_count'])
        types: dict[str, str] = {}
        counts: dict[str, int] = {}
        for item in info['topics_with_message_count']:
            meta = item['topic_metadata']
            if meta.get('serialization_format', 'cdr') != 'cdr':
                return None
            types[str(meta['name'])] = str(meta['type'])
            counts[str(meta['name'])] = int(item['message_count'])
    except (OSError, ValueError, KeyError, TypeError, AttributeError, IndexError):
        return None
    except yaml.YAMLError:
        return None
    channels = mcapbulk.read_channels(bag / str(files[0]), topics)
    if channels is None:
        return None
    for topic, chan in channels.items():  # the file and its metadata must agree
        if chan.msgtype != types.get(topic) or len(chan.log_time_ns) != counts.get(topic):
            return None
    if sum(counts.values()) != count:
        return None
    return _Bulk(start_ns, count, types, channels, _custom_data(bag, doc))


def _stamped_times(chan: mcapbulk.ChannelMessages) -> tuple[npt.NDArray[np.int64],
                                                              FloatArray]:
    """Sample times (header stamp; the log time where the stamp is 0) and first float64."""
    sec, nsec, value = cdr.decode_header_and_first_f64_many(chan.buffer, chan.data_offset,
                                                            chan.data_length)
    stamp = sec * 1_000_000_000 + nsec
    return np.where((sec != 0) | (nsec != 0), stamp, chan.log_time_ns), value


def _trip_from_bulk(bag: Path, bulk: _Bulk, min_velocity_messages: int) -> TripData | None:
    """The TripData of a bag read in bulk (the same checks as the rosbags path)."""
    if bulk.message_count == 0:
        raise BagError(f'{bag}: bag holds no messages')
    for topic, msgtype in bulk.types.items():
        expected = INPUT_TOPICS.get(topic)
        if expected is not None and msgtype != expected:
            raise BagError(f'{bag}: topic {topic} must be {expected}, found {msgtype}')
    if VELOCITY_TOPIC not in bulk.types:
        raise BagError(f'{bag}: no {VELOCITY_TOPIC} topic in the bag')
    t0 = bulk.start_ns
    empty_i = np.zeros(0, np.int64)
    times: dict[str, npt.NDArray[np.int64]] = {}
    values: dict[str, FloatArray] = {}
    try:
        for topic in INPUT_TOPICS:
            chan = bulk.channels.get(topic)
            if chan is None:
                times[topic], values[topic] = empty_i, _empty()
            elif topic == POWER_TOPIC:
                times[topic] = chan.log_time_ns
                values[topic] = cdr.decode_float64_many(chan.buffer, chan.data_offset,
                                                        chan.data_length)
            elif topic == BATTERY_TOPIC:
                return None  # rare: the rosbags path decodes BatteryState
            else:
                times[topic], values[topic] = _stamped_times(chan)
    except cdr.CdrError:
        return None  # big-endian or odd payloads: the rosbags path decodes them
    n_velocity = len(times[VELOCITY_TOPIC])
    if n_velocity == 0:
        raise BagError(f'{bag}: topic {VELOCITY_TOPIC} has no messages')
    if n_velocity < min_velocity_messages:
        raise BagError(f'{bag}: only {n_velocity} {VELOCITY_TOPIC} messages '
                       f'(need at least {min_velocity_messages})')

    def rel(ns: npt.NDArray[np.int64]) -> FloatArray:
        out: FloatArray = (ns - t0).astype(np.float64) * 1e-9
        return out

    return TripData(
        velocity_t_s=rel(times[VELOCITY_TOPIC]), velocity_mps=values[VELOCITY_TOPIC],
        power_t_s=rel(times[POWER_TOPIC]), power_w=values[POWER_TOPIC],
        temperature_t_s=rel(times[TEMPERATURE_TOPIC]),
        temperature_c=values[TEMPERATURE_TOPIC],
        pressure_t_s=rel(times[PRESSURE_TOPIC]), pressure_pa=values[PRESSURE_TOPIC],
        humidity_t_s=rel(times[HUMIDITY_TOPIC]), humidity_rel=values[HUMIDITY_TOPIC],
        t0_ns=t0, has_power=bool(len(times[POWER_TOPIC])), path=str(bag),
        topics=dict(bulk.types),
        battery_t_s=rel(times[BATTERY_TOPIC]), battery_soc=values[BATTERY_TOPIC],
        velocity_log_t_s=rel(bulk.channels[VELOCITY_TOPIC].log_time_ns),
        custom_data=dict(bulk.custom_data))


def read_trip(path: str | os.PathLike[str],
              progress: Callable[[float], None] | None = None,
              min_velocity_messages: int = 1) -> TripData:
    """Read the input topics of a trip bag.

    Args:
        path: rosbag2 directory (MCAP or SQLite3), or a single ``.mcap``/``.db3`` file.
        progress: Optional callable, called with the fraction of messages done (0..1).
        min_velocity_messages: Fewer ``/velocity`` messages than this is a BagError.

    Returns:
        The trip's signals; times in s relative to the bag's first message log time.

    Raises:
        BagError: Missing path, not a bag, unreadable/truncated file, no messages, no
            ``/velocity`` messages, or a known topic with an unexpected message type.
    """
    bag = Path(path)
    _check_path(bag)
    bulk = _bulk_read(bag, set(INPUT_TOPICS))
    if bulk is not None:  # a plain MCAP bag: every topic decoded at once with numpy
        trip = _trip_from_bulk(bag, bulk, min_velocity_messages)
        if trip is not None:
            if progress is not None:
                progress(1.0)
            return trip
    store = typestore()
    # Per topic: lists of sample time [ns], value and log time [ns].
    times: dict[str, list[int]] = {t: [] for t in INPUT_TOPICS}
    values: dict[str, list[float]] = {t: [] for t in INPUT_TOPICS}
    logs: dict[str, list[int]] = {t: [] for t in INPUT_TOPICS}
    with _reading(bag) as reader:
        total = reader.message_count
        topics = {c.topic: c.msgtype for c in reader.connections}
        if total == 0:
            raise BagError(f'{bag}: bag holds no messages')
        conns = _input_connections(reader, bag)
        if VELOCITY_TOPIC not in {c.topic for c in conns}:
            raise BagError(f'{bag}: no {VELOCITY_TOPIC} topic in the bag')
        t0_ns = int(reader.start_time)
        step = max(1, total // 100)
        for done, (conn, log_ns, raw) in enumerate(reader.messages(connections=conns), 1):
            topic = conn.topic
            logs[topic].append(log_ns)
            if topic == POWER_TOPIC:
                if raw[1:2] == b'\x01':
                    value = cdr.decode_float64(raw)
                else:
                    value = cast(Any, store.deserialize_cdr(raw, FLOAT64)).data
                times[topic].append(log_ns)
                values[topic].append(value)
            elif topic == BATTERY_TOPIC:
                msg: Any = store.deserialize_cdr(raw, BATTERY_STATE)
                times[topic].append(_stamp_or_log(msg.header.stamp.sec,
                                                  msg.header.stamp.nanosec, log_ns))
                values[topic].append(float(msg.percentage))
            else:
                if raw[1:2] == b'\x01':
                    sec, nsec, value = decode_header_and_first_f64(raw)
                else:
                    sec, nsec, value = _decode_generic(store, raw, conn.msgtype)
                times[topic].append(_stamp_or_log(sec, nsec, log_ns))  # stamp 0: log time
                values[topic].append(value)
            if progress is not None and done % step == 0:
                progress(done / total)
    if not times[VELOCITY_TOPIC]:
        raise BagError(f'{bag}: topic {VELOCITY_TOPIC} has no messages')
    if len(times[VELOCITY_TOPIC]) < min_velocity_messages:
        raise BagError(f'{bag}: only {len(times[VELOCITY_TOPIC])} {VELOCITY_TOPIC} messages '
                       f'(need at least {min_velocity_messages})')
    if progress is not None:
        progress(1.0)

    # rosbags reads a split bag file by file in the order metadata.yaml lists them: put every
    # topic in log order, as a one-file bag gives it (ties: the order read).
    order = {t: np.argsort(np.asarray(logs[t], dtype=np.int64), kind='stable')
             for t in INPUT_TOPICS}

    def ns(series: dict[str, list[int]], topic: str) -> FloatArray:
        arr = np.asarray(series[topic], dtype=np.int64)[order[topic]]
        return (arr - t0_ns).astype(np.float64) * 1e-9

    def rel(topic: str) -> FloatArray:
        return ns(times, topic)

    def val(topic: str) -> FloatArray:
        return np.asarray(values[topic], dtype=np.float64)[order[topic]]

    return TripData(
        velocity_t_s=rel(VELOCITY_TOPIC), velocity_mps=val(VELOCITY_TOPIC),
        power_t_s=rel(POWER_TOPIC), power_w=val(POWER_TOPIC),
        temperature_t_s=rel(TEMPERATURE_TOPIC), temperature_c=val(TEMPERATURE_TOPIC),
        pressure_t_s=rel(PRESSURE_TOPIC), pressure_pa=val(PRESSURE_TOPIC),
        humidity_t_s=rel(HUMIDITY_TOPIC), humidity_rel=val(HUMIDITY_TOPIC),
        t0_ns=t0_ns, has_power=bool(times[POWER_TOPIC]), path=str(bag), topics=topics,
        battery_t_s=rel(BATTERY_TOPIC), battery_soc=val(BATTERY_TOPIC),
        velocity_log_t_s=ns(logs, VELOCITY_TOPIC), custom_data=_custom_data(bag))


def _load_yaml(text: str) -> Any:
    """``yaml.safe_load`` with libyaml's parser when PyYAML has it (10x faster here)."""
    import yaml
    return yaml.load(text, Loader=getattr(yaml, 'CSafeLoader', yaml.SafeLoader))  # noqa: S506


def _custom_data(bag: Path, doc: Any = None) -> dict[str, str]:
    """The ``custom_data`` mapping of a rosbag2 directory's ``metadata.yaml`` ({} if none).

    ``doc``: the already parsed ``metadata.yaml``, if the caller has it.
    """
    meta = bag / 'metadata.yaml' if bag.is_dir() else bag.parent / 'metadata.yaml'
    try:
        if doc is None:
            doc = _load_yaml(meta.read_text(encoding='utf-8'))
        data = doc['rosbag2_bagfile_information'].get('custom_data') or {}
    except (OSError, KeyError, TypeError, AttributeError, ValueError):
        return {}
    return {str(k): str(v) for k, v in data.items()} if isinstance(data, dict) else {}


@dataclass(frozen=True)
class RawConnection:
    """A recorded connection as :func:`raw_messages` gives it."""

    id: int
    topic: str
    msgtype: str
    offered_qos_profiles: list[Any]


def _read_mapped(bag: Path, read: Callable[[], Any]) -> Any:
    """``read()``, its bad-data errors mapped as :func:`_reading` maps them."""
    with _bad_data_as_bag_error(bag):
        return read()


@contextlib.contextmanager
def raw_messages(path: str | os.PathLike[str], topics: Iterable[str]
                 ) -> Iterator[tuple[list[RawConnection], Iterator[tuple[int, int, bytes]]]]:
    """The connections of ``topics`` in a bag and an iterator over their messages, undecoded,
    in log order: ``(connection id, log time [ns], CDR bytes)`` (to copy them elsewhere).

    Only the reading is mapped to BagError (the opening and each next message): what the body
    of the ``with`` raises -- a writer's error, say -- propagates as it is.

    Raises:
        BagError: missing, unreadable or corrupt bag (the message names it).
    """
    from rosbags.highlevel import AnyReader
    bag = Path(path)
    _check_path(bag)
    wanted = set(topics)
    reader = _read_mapped(bag, lambda: AnyReader([bag], default_typestore=typestore()))
    _read_mapped(bag, reader.open)
    try:
        conns = [c for c in reader.connections if c.topic in wanted]
        out = [RawConnection(c.id, c.topic, c.msgtype,
                             list(getattr(c.ext, 'offered_qos_profiles', None) or ()))
               for c in conns]
        source = _read_mapped(bag, lambda: reader.messages(connections=conns))

        def messages() -> Iterator[tuple[int, int, bytes]]:
            while True:
                try:
                    c, t_ns, raw = _read_mapped(bag, lambda: next(source))
                except StopIteration:
                    return
                yield c.id, int(t_ns), raw
        yield out, messages()
    finally:
        with contextlib.suppress(Exception):
            reader.close()


def read_float64_topics(path: str | os.PathLike[str], topics: tuple[str, ...],
                        required: tuple[str, ...] | None = None
                        ) -> dict[str, tuple[FloatArray, FloatArray]]:
    """Read ``std_msgs/msg/Float64`` topics of a bag: ``{topic: (t_s, values)}``.

    Times are log times [s] relative to the bag's first message. Topics not in the bag map to
    empty arrays unless they are ``required`` (default: all of ``topics``).

    Raises:
        BagError: missing or unreadable bag, no messages, a required topic absent or empty,
            or one of ``topics`` with another message type.
    """
    bag = Path(path)
    _check_path(bag)
    bulk = _bulk_read(bag, set(topics))
    if bulk is not None:
        found = _float64_from_bulk(bag, bulk, topics, required)
        if found is not None:
            return found
    store = typestore()
    times: dict[str, list[int]] = {t: [] for t in topics}
    values: dict[str, list[float]] = {t: [] for t in topics}
    with _reading(bag) as reader:
        if reader.message_count == 0:
            raise BagError(f'{bag}: bag holds no messages')
        conns = []
        for conn in reader.connections:
            if conn.topic not in times:
                continue
            if conn.msgtype != FLOAT64:
                raise BagError(f'{bag}: topic {conn.topic} must be {FLOAT64}, '
                               f'found {conn.msgtype}')
            conns.append(conn)
        t0_ns = int(reader.start_time)
        for conn, log_ns, raw in reader.messages(connections=conns):
            value = (cdr.decode_float64(raw) if raw[1:2] == b'\x01'
                     else cast(Any, store.deserialize_cdr(raw, FLOAT64)).data)
            times[conn.topic].append(log_ns)
            values[conn.topic].append(value)
    for topic in (topics if required is None else required):
        if not times[topic]:
            raise BagError(f'{bag}: no {topic} messages (std_msgs/msg/Float64)')
    out = {}
    for t in topics:  # in log order, also for a split bag listed out of order (see read_trip)
        log = np.asarray(times[t], dtype=np.int64)
        order = np.argsort(log, kind='stable')
        out[t] = ((log[order] - t0_ns).astype(np.float64) * 1e-9,
                  np.asarray(values[t], dtype=np.float64)[order])
    return out


def _float64_from_bulk(bag: Path, bulk: _Bulk, topics: tuple[str, ...],
                       required: tuple[str, ...] | None
                       ) -> dict[str, tuple[FloatArray, FloatArray]] | None:
    """:func:`read_float64_topics` of a bag read in bulk (the same checks)."""
    if bulk.message_count == 0:
        raise BagError(f'{bag}: bag holds no messages')
    for topic in topics:
        if topic in bulk.types and bulk.types[topic] != FLOAT64:
            raise BagError(f'{bag}: topic {topic} must be {FLOAT64}, found {bulk.types[topic]}')
    out: dict[str, tuple[FloatArray, FloatArray]] = {}
    try:
        for topic in topics:
            chan = bulk.channels.get(topic)
            if chan is None:
                out[topic] = (_empty(), _empty())
                continue
            value = cdr.decode_float64_many(chan.buffer, chan.data_offset, chan.data_length)
            out[topic] = ((chan.log_time_ns - bulk.start_ns).astype(np.float64) * 1e-9, value)
    except cdr.CdrError:
        return None
    for topic in (topics if required is None else required):
        if not len(out[topic][0]):
            raise BagError(f'{bag}: no {topic} messages (std_msgs/msg/Float64)')
    return out


def _decode_generic(store: Typestore, raw: bytes | memoryview,
                    msgtype: str) -> tuple[int, int, float]:
    """Decode a stamped message with rosbags (big-endian fallback of the hand decoder)."""
    msg: Any = store.deserialize_cdr(bytes(raw), msgtype)
    stamp = msg.header.stamp
    if msgtype == TWIST_STAMPED:
        value = msg.twist.linear.x
    elif msgtype == TEMPERATURE:
        value = msg.temperature
    elif msgtype == FLUID_PRESSURE:
        value = msg.fluid_pressure
    else:
        value = msg.relative_humidity
    return int(stamp.sec), int(stamp.nanosec), float(value)


def _to_ns(t0_ns: int, t_s: npt.ArrayLike) -> npt.NDArray[np.int64]:
    return int(t0_ns) + np.round(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64)


def _write_atomic(path: Path, streams: list[tuple[str, str, npt.NDArray[np.int64],
                                                   list[bytes]]],
                  overwrite: bool, custom_data: Mapping[str, str] | None = None) -> None:
    """Write ``(topic, type, log_times_ns, payloads)`` streams merged in log-time order.

    Ties in log time keep the order of the streams as given.
    """
    if path.exists() and not overwrite:
        raise BagError(f'{path}: exists already, not overwriting')
    path.parent.mkdir(parents=True, exist_ok=True)
    tempfiles.remove_stale(path.parent, path.name)
    tmpdir = path.parent / tempfiles.temp_name(path.name)
    tmpdir.mkdir()
    tmp = tmpdir / 'bag'
    all_t = np.concatenate([s[2] for s in streams]) if streams else np.zeros(0, np.int64)
    which = np.concatenate([np.full(len(s[2]), i, dtype=np.int64)
                            for i, s in enumerate(streams)]) if streams else all_t
    index = np.concatenate([np.arange(len(s[2])) for s in streams]) if streams else all_t
    order = np.lexsort((index, which, all_t))
    from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
    try:
        with Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            for key, value in (custom_data or {}).items():
                writer.set_custom_data(key, value)
            conns = [writer.add_connection(topic, msgtype, typestore=typestore())
                     for topic, msgtype, _, _ in streams]
            for k in order.tolist():
                i = int(which[k])
                j = int(index[k])
                writer.write(conns[i], int(all_t[k]), streams[i][3][j])
        # Replacing an existing bag takes two renames: journaled (see tempfiles), so that a
        # kill between them is rolled forward by the next writer instead of losing both.
        tempfiles.commit_renames([tempfiles.Rename(
            tmp, path, tmpdir, path.parent / tempfiles.temp_name(path.name))])
    except (WriterError, OSError, ValueError) as err:
        raise BagError(f'{path}: cannot write bag ({err})') from err
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)


def write_float64_topics(path: str | os.PathLike[str], t0_ns: int,
                         topics: Mapping[str, tuple[npt.ArrayLike, npt.ArrayLike]],
                         overwrite: bool = False,
                         custom_data: Mapping[str, str] | None = None) -> None:
    """Write ``std_msgs/msg/Float64`` topics into a new MCAP rosbag2 directory.

    Args:
        path: Output bag directory (must not exist unless ``overwrite``).
        t0_ns: Time origin [ns since the epoch]; log time = ``t0_ns + t_s``.
        topics: Topic name -> ``(t_s, values)`` arrays (times [s] relative to ``t0_ns``).
        overwrite: Replace an existing ``path`` (only once the new bag is complete).

    Raises:
        BagError: ``path`` exists (without ``overwrite``), mismatched arrays, write failure.
    """
    streams = []
    for topic, (t_s, value) in topics.items():
        t_arr = np.asarray(t_s, dtype=np.float64)
        v_arr = np.asarray(value, dtype=np.float64)
        if t_arr.shape != v_arr.shape or t_arr.ndim != 1:
            raise BagError(f'{topic}: times and values must be 1-D arrays of equal length')
        payload = cdr.encode_float64_many(v_arr)
        streams.append((topic, FLOAT64, _to_ns(t0_ns, t_arr), payload))
    _write_atomic(Path(path), streams, overwrite, custom_data)


def write_trip_bag(path: str | os.PathLike[str], trip: TripData, t0_ns: int | None = None,
                   overwrite: bool = False,
                   custom_data: Mapping[str, str] | None = None) -> None:
    """Write a trip's input topics (CONTRACT section 2) into a new MCAP rosbag2 directory.

    ``/velocity`` gets ``header.stamp`` = log time = sample time; ``/powertrain/dc_power``
    log time = sample time; weather messages get ``header.stamp`` = log time = sample time.
    Empty signals are not written (no connection). ``battery_*`` is written as
    ``sensor_msgs/msg/BatteryState`` with only ``percentage`` set.

    Args:
        path: Output bag directory (must not exist unless ``overwrite``).
        trip: The signals; times [s] relative to the time origin.
        t0_ns: Time origin [ns since the epoch]; default ``trip.t0_ns``.
        overwrite: Replace an existing ``path`` (only once the new bag is complete).

    Raises:
        BagError: ``path`` exists (without ``overwrite``), mismatched arrays, write failure.
    """
    origin = trip.t0_ns if t0_ns is None else int(t0_ns)
    streams: list[tuple[str, str, npt.NDArray[np.int64], list[bytes]]] = []

    def arrays(t_s: FloatArray, value: FloatArray, name: str) -> tuple[npt.NDArray[np.int64],
                                                                        list[float]]:
        t_arr = np.asarray(t_s, dtype=np.float64)
        v_arr = np.asarray(value, dtype=np.float64)
        if t_arr.shape != v_arr.shape or t_arr.ndim != 1:
            raise BagError(f'{name}: times and values must be 1-D arrays of equal length')
        return _to_ns(origin, t_arr), v_arr.tolist()

    t_ns, vals = arrays(trip.velocity_t_s, trip.velocity_mps, 'velocity')
    streams.append((VELOCITY_TOPIC, TWIST_STAMPED, t_ns,
                    [encode_twist_stamped(t, v)
                     for t, v in zip(t_ns.tolist(), vals, strict=True)]))
    t_ns, vals = arrays(trip.power_t_s, trip.power_w, 'power')
    if vals:
        streams.append((POWER_TOPIC, FLOAT64, t_ns,
                        cdr.encode_float64_many(np.asarray(vals, dtype=np.float64))))
    for topic, msgtype, t_s, value in (
            (TEMPERATURE_TOPIC, TEMPERATURE, trip.temperature_t_s, trip.temperature_c),
            (PRESSURE_TOPIC, FLUID_PRESSURE, trip.pressure_t_s, trip.pressure_pa),
            (HUMIDITY_TOPIC, RELATIVE_HUMIDITY, trip.humidity_t_s, trip.humidity_rel)):
        t_ns, vals = arrays(t_s, value, topic)
        if vals:
            streams.append((topic, msgtype, t_ns,
                            [encode_scalar_with_variance(t, v)
                             for t, v in zip(t_ns.tolist(), vals, strict=True)]))
    t_ns, vals = arrays(trip.battery_t_s, trip.battery_soc, 'battery')
    if vals:
        store = typestore()
        cls = store.types[BATTERY_STATE]
        hdr = store.types['std_msgs/msg/Header']
        stamp = store.types['builtin_interfaces/msg/Time']
        payload = []
        for t, v in zip(t_ns.tolist(), vals, strict=True):
            sec, nsec = divmod(t, 1_000_000_000)
            msg = cls(header=hdr(stamp=stamp(sec=sec, nanosec=nsec), frame_id='battery'),
                      voltage=float('nan'), temperature=float('nan'), current=float('nan'),
                      charge=float('nan'), capacity=float('nan'),
                      design_capacity=float('nan'), percentage=v,
                      power_supply_status=0, power_supply_health=0,
                      power_supply_technology=0, present=True,
                      cell_voltage=np.zeros(0, np.float32),
                      cell_temperature=np.zeros(0, np.float32), location='', serial_number='')
            payload.append(bytes(store.serialize_cdr(msg, BATTERY_STATE)))
        streams.append((BATTERY_TOPIC, BATTERY_STATE, t_ns, payload))
    _write_atomic(Path(path), streams, overwrite, custom_data)

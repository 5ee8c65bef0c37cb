"""Tests of busenergy_ros.bagio: round trip, hand CDR decoder, independent MCAP reader, errors."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from busenergy_ros import bagio, cdr
from busenergy_ros.bagio import BagError, TripData

T0_NS = 1_728_977_400_000_000_000


def _trip(n: int = 200) -> TripData:
    rng = np.random.default_rng(3)
    t = np.arange(n) * 0.1 + np.r_[0.0, rng.uniform(-0.002, 0.002, n - 1)]
    tw = np.arange(0.0, n * 0.1, 1.0)
    return TripData(velocity_t_s=t, velocity_mps=np.round(rng.uniform(0, 15, n), 2),
                    power_t_s=t + 0.001, power_w=rng.normal(0, 5e4, n),
                    temperature_t_s=tw, temperature_c=12.0 + 0.1 * tw,
                    pressure_t_s=tw, pressure_pa=101200.0 + tw,
                    humidity_t_s=tw, humidity_rel=np.full(tw.size, 0.75), t0_ns=T0_NS)


def test_round_trip(tmp_path: Path) -> None:
    trip = _trip()
    bag = tmp_path / 'trip'
    bagio.write_trip_bag(bag, trip)
    got = bagio.read_trip(bag)
    assert got.t0_ns == T0_NS
    assert got.has_power
    for name in ('velocity', 'power', 'temperature', 'pressure', 'humidity'):
        np.testing.assert_allclose(getattr(got, f'{name}_t_s'), getattr(trip, f'{name}_t_s'),
                                   atol=1e-9)
    np.testing.assert_array_equal(got.velocity_mps, trip.velocity_mps)
    np.testing.assert_array_equal(got.power_w, trip.power_w)
    np.testing.assert_array_equal(got.temperature_c, trip.temperature_c)
    np.testing.assert_array_equal(got.pressure_pa, trip.pressure_pa)
    np.testing.assert_array_equal(got.humidity_rel, trip.humidity_rel)
    assert got.topics['/velocity'] == 'geometry_msgs/msg/TwistStamped'
    with pytest.raises(BagError, match='exists'):
        bagio.write_trip_bag(bag, trip)
    bagio.write_trip_bag(bag, trip, overwrite=True)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith('.')]


def test_log_order_and_progress(tmp_path: Path) -> None:
    bag = tmp_path / 'trip'
    bagio.write_trip_bag(bag, _trip())
    seen: list[float] = []
    bagio.read_trip(bag, progress=seen.append)
    assert seen and seen[-1] == 1.0


def test_hand_decoder_matches_rosbags() -> None:
    store = bagio.typestore()
    for frame in ('', 'a', 'base_link', 'weather_station_0123'):
        raw = bagio.encode_twist_stamped(T0_NS + 123_456_789, 7.25, frame)
        msg = store.deserialize_cdr(raw, bagio.TWIST_STAMPED)
        sec, nsec, value = bagio.decode_header_and_first_f64(raw)
        assert (sec, nsec, value) == (msg.header.stamp.sec, msg.header.stamp.nanosec,
                                      msg.twist.linear.x)
        assert msg.header.frame_id == frame
        # Our encoder equals rosbags' serializer.
        assert bytes(store.serialize_cdr(msg, bagio.TWIST_STAMPED)) == raw
        for msgtype, attr in ((bagio.TEMPERATURE, 'temperature'),
                              (bagio.FLUID_PRESSURE, 'fluid_pressure'),
                              (bagio.RELATIVE_HUMIDITY, 'relative_humidity')):
            raw = bagio.encode_scalar_with_variance(T0_NS + 5, 1.5, frame)
            msg = store.deserialize_cdr(raw, msgtype)
            assert bagio.decode_header_and_first_f64(raw)[2] == getattr(msg, attr) == 1.5
    raw = cdr.encode_float64(-12345.678)
    assert cdr.decode_float64(raw) == store.deserialize_cdr(raw, bagio.FLOAT64).data
    msg = store.deserialize_cdr(raw, bagio.FLOAT64)
    big = bytes(store.serialize_cdr(msg, bagio.FLOAT64, little_endian=False))
    with pytest.raises(ValueError):
        cdr.decode_float64(big)


def test_independent_mcap_reader(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    trip = _trip(50)
    bag = tmp_path / 'trip'
    bagio.write_trip_bag(bag, trip)
    bagio.write_float64_topics(tmp_path / 'out', T0_NS,
                               {'/predicted_power': (trip.velocity_t_s, trip.power_w)})
    speeds = []
    (mcap_file,) = bag.glob('*.mcap')
    with mcap_file.open('rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, ros in reader.iter_decoded_messages():
            if channel.topic == '/velocity':
                speeds.append(ros.twist.linear.x)
                assert message.log_time == ros.header.stamp.sec * 10**9 \
                    + ros.header.stamp.nanosec
    np.testing.assert_array_equal(speeds, trip.velocity_mps)
    (mcap_file,) = (tmp_path / 'out').glob('*.mcap')
    with mcap_file.open('rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        values = [ros.data for *_, ros in reader.iter_decoded_messages()]
    np.testing.assert_array_equal(values, trip.power_w)


def _write_raw(path: Path, storage: StoragePlugin, topics: dict[str, str],
               n: int = 5) -> None:
    store = bagio.typestore()
    with Writer(path, version=9, storage_plugin=storage) as writer:
        for topic, msgtype in topics.items():
            conn = writer.add_connection(topic, msgtype, typestore=store)
            for k in range(n):
                if msgtype == bagio.TWIST_STAMPED:
                    raw = bagio.encode_twist_stamped(T0_NS + k * 10**8, float(k))
                elif msgtype == bagio.FLOAT64:
                    raw = cdr.encode_float64(float(k))
                else:
                    raw = bagio.encode_scalar_with_variance(T0_NS + k * 10**8, float(k))
                writer.write(conn, T0_NS + k * 10**8, raw)


def test_sqlite3_bag_readable(tmp_path: Path) -> None:
    bag = tmp_path / 'sq'
    _write_raw(bag, StoragePlugin.SQLITE3, {'/velocity': bagio.TWIST_STAMPED,
                                            '/powertrain/dc_power': bagio.FLOAT64,
                                            '/other': bagio.FLOAT64})
    trip = bagio.read_trip(bag)
    np.testing.assert_array_equal(trip.velocity_mps, np.arange(5.0))
    np.testing.assert_allclose(trip.power_t_s, np.arange(5) * 0.1)
    assert trip.temperature_c.size == 0
    assert '/other' in trip.topics


def test_errors(tmp_path: Path) -> None:
    with pytest.raises(BagError, match='does not exist'):
        bagio.read_trip(tmp_path / 'missing')
    (tmp_path / 'plain').mkdir()
    with pytest.raises(BagError, match='not a rosbag2'):
        bagio.read_trip(tmp_path / 'plain')
    empty = tmp_path / 'empty'
    with Writer(empty, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        writer.add_connection('/velocity', bagio.TWIST_STAMPED, typestore=bagio.typestore())
    with pytest.raises(BagError, match='no messages'):
        bagio.read_trip(empty)
    novel = tmp_path / 'novel'
    _write_raw(novel, StoragePlugin.MCAP, {'/powertrain/dc_power': bagio.FLOAT64})
    with pytest.raises(BagError, match='/velocity'):
        bagio.read_trip(novel)
    wrong = tmp_path / 'wrong'
    _write_raw(wrong, StoragePlugin.MCAP, {'/velocity': bagio.FLOAT64})
    with pytest.raises(BagError, match='TwistStamped'):
        bagio.read_trip(wrong)


def test_truncated_mcap(tmp_path: Path) -> None:
    bag = tmp_path / 'trip'
    bagio.write_trip_bag(bag, _trip(2000))
    cut = tmp_path / 'cut'
    shutil.copytree(bag, cut)
    (mcap_file,) = cut.glob('*.mcap')
    data = mcap_file.read_bytes()
    mcap_file.write_bytes(data[:len(data) // 2])
    with pytest.raises(BagError):
        bagio.read_trip(cut)


def test_bundled_reference_bag_decodes() -> None:
    bag = Path(__file__).resolve().parents[1] / 'bags' / 'reference_trip'
    if not bag.exists():
        pytest.skip('bundled bag not generated')
    trip = bagio.read_trip(bag)
    assert trip.velocity_t_s.size > 10000 and trip.has_power
    assert trip.velocity_t_s[0] == 0.0


def test_custom_data_marks_synthetic_bags_and_log_times(tmp_path: Path) -> None:
    trip = _trip()
    bagio.write_trip_bag(tmp_path / 'syn', trip, custom_data={bagio.SYNTHETIC_KEY: 'true'})
    bagio.write_trip_bag(tmp_path / 'plain', trip)
    syn = bagio.read_trip(tmp_path / 'syn')
    assert syn.synthetic and not bagio.read_trip(tmp_path / 'plain').synthetic
    np.testing.assert_allclose(syn.velocity_log_t_s, syn.velocity_t_s, atol=1e-9)
    root = Path(__file__).resolve().parents[1]
    assert bagio.read_trip(root / 'bags' / 'reference_trip').synthetic


def test_bulk_decoding_equals_rosbags_message_by_message(tmp_path: Path) -> None:
    """The numpy bulk reader (busenergy_ros.mcapbulk + cdr) gives exactly rosbags' trip."""
    import numpy as np

    from busenergy_ros import cdr, mcapbulk
    root = Path(__file__).resolve().parents[1]
    rng = np.random.default_rng(3)
    n = 500
    made = bagio.TripData(velocity_t_s=np.sort(rng.uniform(0, 60, n)),
                          velocity_mps=rng.uniform(0, 20, n),
                          power_t_s=np.sort(rng.uniform(0, 60, n)), power_w=rng.normal(0, 5e4, n),
                          temperature_t_s=np.arange(5.0), temperature_c=rng.normal(10, 5, 5),
                          pressure_t_s=np.arange(3.0), pressure_pa=rng.normal(1e5, 500, 3))
    bagio.write_trip_bag(tmp_path / 'made', made, t0_ns=1_700_000_000_000_000_000)
    for bag in (root / 'bags' / 'reference_trip', tmp_path / 'made'):
        assert bagio._bulk_read(bag, set(bagio.INPUT_TOPICS)) is not None
        bulk = bagio.read_trip(bag)
        original = bagio._bulk_read
        try:
            bagio._bulk_read = lambda *_: None  # type: ignore[assignment]
            slow = bagio.read_trip(bag)
        finally:
            bagio._bulk_read = original
        for name in bulk.__dataclass_fields__:
            a, b = getattr(bulk, name), getattr(slow, name)
            if isinstance(a, np.ndarray):
                assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), name
            else:
                assert a == b, name
    # a damaged file is not read in bulk: rosbags reports it
    damaged = tmp_path / 'damaged'
    shutil.copytree(tmp_path / 'made', damaged)
    mcap_file = next(damaged.glob('*.mcap'))
    mcap_file.write_bytes(mcap_file.read_bytes()[:-100])
    assert mcapbulk.read_channels(mcap_file, {bagio.VELOCITY_TOPIC}) is None
    with pytest.raises(bagio.BagError):
        bagio.read_trip(damaged)
    # the vectorised CDR decoders agree with the per-message ones
    raws = [bagio.encode_twist_stamped(10**9 * k + 7, 0.5 * k, 'f' * (k % 9)) for k in range(30)]
    buf = np.frombuffer(b''.join(raws), dtype=np.uint8)
    lengths = np.array([len(r) for r in raws], dtype=np.int64)
    offsets = np.concatenate(([0], np.cumsum(lengths)[:-1])).astype(np.int64)
    sec, nsec, value = cdr.decode_header_and_first_f64_many(buf, offsets, lengths)
    assert [(int(a), int(b), float(c)) for a, b, c in zip(sec, nsec, value, strict=True)] == [
        cdr.decode_header_and_first_f64(r) for r in raws]


def test_a_program_bug_is_not_reported_as_a_corrupt_bag(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """Bad data is a BagError naming the bag; an error raised by our own code is a bug and
    propagates unchanged (issue 9: no catch-all that reports KeyError as "corrupt bag")."""
    bag = tmp_path / 'trip'
    bagio.write_trip_bag(bag, _trip())
    monkeypatch.setattr(bagio, '_bulk_read', lambda *_: None)  # the rosbags path

    def broken(sec: int, nsec: int, log_ns: int) -> int:
        raise KeyError('a bug in our code')

    monkeypatch.setattr(bagio, '_stamp_or_log', broken)
    with pytest.raises(KeyError, match='a bug'):
        bagio.read_trip(bag)
    monkeypatch.undo()
    # A truncated file: the library's errors become one BagError that names the bag.
    mcap = next(bag.glob('*.mcap'))
    mcap.write_bytes(mcap.read_bytes()[:len(mcap.read_bytes()) // 2])
    monkeypatch.setattr(bagio, '_bulk_read', lambda *_: None)
    with pytest.raises(BagError, match='corrupt or truncated') as info:
        bagio.read_trip(bag)
    assert str(bag) in str(info.value) and '\n' not in str(info.value)


def _split_bag(path: Path, trip: TripData, edges_s: list[float], order: list[int]) -> None:
    """``trip`` as a rosbag2 directory split into one MCAP file per time slice (``ros2 bag
    record --max-bag-size``), ``metadata.yaml`` listing the files in ``order``."""
    import yaml
    path.mkdir()
    infos = []
    bounds = [-np.inf, *edges_s, np.inf]
    for k in range(len(bounds) - 1):
        def part(t: np.ndarray, v: np.ndarray, k: int = k) -> tuple[np.ndarray, np.ndarray]:
            keep = (t >= bounds[k]) & (t < bounds[k + 1])
            return t[keep], v[keep]
        vt, vv = part(trip.velocity_t_s, trip.velocity_mps)
        pt, pv = part(trip.power_t_s, trip.power_w)
        tt, tv = part(trip.temperature_t_s, trip.temperature_c)
        slice_ = TripData(velocity_t_s=vt, velocity_mps=vv, power_t_s=pt, power_w=pv,
                          temperature_t_s=tt, temperature_c=tv, t0_ns=trip.t0_ns)
        bagio.write_trip_bag(path / f'part{k}', slice_)
        (path / f'part{k}' / 'bag.mcap').rename(path / f'trip_{k}.mcap')
        infos.append(yaml.safe_load((path / f'part{k}' / 'metadata.yaml').read_text())[
            'rosbag2_bagfile_information'])
        shutil.rmtree(path / f'part{k}')
    meta = dict(infos[0])
    meta['relative_file_paths'] = [f'trip_{k}.mcap' for k in order]
    meta['files'] = [{**infos[k]['files'][0], 'path': f'trip_{k}.mcap'} for k in order]
    start = min(i['starting_time']['nanoseconds_since_epoch'] for i in infos)
    meta['starting_time'] = {'nanoseconds_since_epoch': start}
    meta['message_count'] = sum(i['message_count'] for i in infos)
    counts: dict[str, int] = {}
    for info in infos:
        for item in info['topics_with_message_count']:
            name = item['topic_metadata']['name']
            counts[name] = counts.get(name, 0) + item['message_count']
    meta['topics_with_message_count'] = [
        {**item, 'message_count': counts[item['topic_metadata']['name']]}
        for item in infos[0]['topics_with_message_count']]
    (path / 'metadata.yaml').write_text(yaml.safe_dump({'rosbag2_bagfile_information': meta}))


@pytest.mark.parametrize('order', [[0, 1, 2], [2, 0, 1], [2, 1, 0]])
def test_split_bag_reads_in_log_order_whatever_order_metadata_lists(tmp_path: Path,
                                                                    order: list[int]) -> None:
    # rosbags reads a split bag file by file in the order of metadata.yaml's
    # relative_file_paths; a list out of time order gave the messages out of log order, and
    # diagnose on the bundled trip split in three, listed in reverse, found a road grade of
    # -0.031..+0.021 instead of -0.041 (net error after 6.4 % instead of 3.4 %).
    trip = _trip(300)
    bag = tmp_path / 'split'
    _split_bag(bag, trip, [10.0, 20.0], order)
    got = bagio.read_trip(bag)
    one = tmp_path / 'one'
    bagio.write_trip_bag(one, TripData(velocity_t_s=trip.velocity_t_s,
                                       velocity_mps=trip.velocity_mps,
                                       power_t_s=trip.power_t_s, power_w=trip.power_w,
                                       temperature_t_s=trip.temperature_t_s,
                                       temperature_c=trip.temperature_c, t0_ns=T0_NS))
    want = bagio.read_trip(one)
    for name in ('velocity_t_s', 'velocity_mps', 'velocity_log_t_s', 'power_t_s', 'power_w',
                 'temperature_t_s', 'temperature_c'):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    power = bagio.read_float64_topics(bag, (bagio.POWER_TOPIC,))[bagio.POWER_TOPIC]
    np.testing.assert_array_equal(power[0], want.power_t_s)
    np.testing.assert_array_equal(power[1], want.power_w)

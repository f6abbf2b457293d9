"""The recording's template encoder (slots found from markers, checked against a second
build) and the decimation of the view by log time."""

from __future__ import annotations

import numpy as np
import pytest

from fleetctl.sinks.packed import Decimation
from google.protobuf import timestamp_pb2

from fleetctl.sinks.protobuf import STAMP_WIDTH, Template, message_class, stamp_marker, stamps


def _taken(decimation: Decimation, times_ns) -> list[int]:
    return [k for k, t in enumerate(times_ns) if decimation.take(t)]


@pytest.mark.parametrize("rate_hz, hz, every", [(100.0, 20.0, 5), (100.0, 1.0, 100), (300.0, 20.0, 15),
                                                (144.0, 20.0, 7), (500.0, 10.0, 50), (10.0, 20.0, 1)])
def test_at_a_fixed_rate_the_view_takes_the_ticks_counting_would(rate_hz, hz, every):
    period_ns = round(1e9 / rate_hz)  # the loop's deadlines, in integer ns
    times = [123_456_789 + k * period_ns for k in range(2000)]
    assert _taken(Decimation(hz, 1.0 / rate_hz), times) == list(range(0, 2000, every))


def test_at_a_varying_rate_the_view_follows_the_clock_not_the_tick_count():
    rng = np.random.default_rng(3)
    times = np.cumsum(rng.integers(2_000_000, 30_000_000, size=3000)).tolist()  # 2–30 ms apart
    taken = [times[k] for k in _taken(Decimation(20.0, 0.01), times)]
    gaps = np.diff(taken)
    assert gaps.min() >= 45_000_000  # 1/20 s less half the nominal 10 ms period
    assert gaps.max() < 50_000_000 + 30_000_000  # the first tick once it is due
    assert _taken(Decimation(0.0, 0.01), times) == []


def _vec2(d, q, I, b, t):  # noqa: E741
    return message_class("fleetctl.Vec2")(x=d[0], y=d[1]).SerializeToString()


def test_a_template_encodes_what_the_runtime_encodes_every_bit():
    robot = message_class("fleetctl.Robot")

    def build(d, q, I, b, t):  # noqa: E741
        return robot(id="R1", role="leader", pose={"x": d[0], "y": d[1], "theta": d[2]}, pose_valid=b[0],
                     v=d[3], w=d[4], saturated=b[1], stopped=b[2]).SerializeToString()

    template = Template(build, {"d": 5, "b": 3})
    rng = np.random.default_rng(1)
    d = rng.standard_normal((40, 5)) * 10.0 ** rng.uniform(-300, 300, (40, 5))
    d[3, 1], d[4, 2], d[5, 0] = np.nan, -np.inf, 0.0
    b = rng.random((40, 3)) < 0.5
    assert template.rows(40, d=d, b=b) == [build(row, (), (), flags, None) for row, flags in zip(d, b)]


def test_a_value_written_twice_fills_both_places_and_a_varint_is_refused():
    twice = Template(lambda d, q, I, b, t: _vec2(d, q, I, b, t) * 2, {"d": 2})  # noqa: E741
    assert twice.rows(1, d=[[np.nan, 7.0]]) == [_vec2([np.nan, 7.0], 0, 0, 0, 0) * 2]
    with pytest.raises(ValueError, match="fixed-width"):  # a message whose length depends on a value
        Template(lambda d, q, I, b, t: _vec2(d, q, I, b, t) * (1 + int(b[0])), {"d": 2, "b": 1})  # noqa: E741


def test_a_timestamp_marker_that_clashes_with_a_constant_is_refused():
    marker = stamps([stamp_marker()])[0].tobytes()  # a constant holding the marker time's timestamp

    def build(d, q, I, b, t):  # noqa: E741
        return _vec2(d, q, I, b, t) + stamps([t])[0].tobytes() + marker

    with pytest.raises(ValueError, match="reproduce"):
        Template(build, {"d": 2}, stamped=True)


@pytest.mark.parametrize("t_ns", [0, 999, 10**9, 10**9 + 1, 123_456_789_012_345, -5])
def test_every_time_has_one_timestamp_length_that_readers_decode_as_the_time(t_ns):
    (body,) = stamps([t_ns])
    assert len(body) == STAMP_WIDTH
    decoded = timestamp_pb2.Timestamp.FromString(body.tobytes())
    assert (decoded.seconds, decoded.nanos) == divmod(max(0, t_ns), 10**9)
    sdk = timestamp_pb2.Timestamp(seconds=(1 << 28) + 0x35, nanos=(1 << 28) + 0x35).SerializeToString()
    assert stamps([stamp_marker()])[0].tobytes() == sdk  # the marker: as the SDK writes it, no padding


def test_a_stamped_template_fills_each_ticks_time():
    def build(d, q, I, b, t):  # noqa: E741
        return _vec2(d, q, I, b, t) + b"\x1a\x0c" + stamps([t])[0].tobytes()

    template = Template(build, {"d": 2}, stamped=True)
    times = [0, 999, 123_456_789_012_345]
    assert template.rows(3, d=[[1.5, -2.0]] * 3, stamps=stamps(times)) == [build([1.5, -2.0], 0, 0, 0, t)
                                                                          for t in times]

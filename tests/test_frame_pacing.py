"""Frame-paced ticks (``pacing: frames``): a tick as each new pose frame arrives.

On the simulated clock the simulated mocap streams at ``rate_hz`` on a grid, so every
figure here is exact: tick times, coalescing above ``max_rate_hz``, the pose-timeout
floor, lateness from the frame's arrival, recordings that recompute bit for bit.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from click.testing import CliRunner
from fleetctl_adapters.natnet import NatNetPoseSource
from fleetctl_adapters.natnet.mailbox import FrameMailbox
from natnet_helpers import fake_context

from fleetctl import EMPTY_FRAME, PoseFrame, PoseSourceBase
from fleetctl.audit.recompute import recompute
from fleetctl.audit.report import report
from fleetctl.cli import main
from fleetctl.clock import SimClock
from fleetctl.config import parse_fleet
from fleetctl.errors import FleetError
from fleetctl.reasons import Hold
from fleetctl.session.adapters import open_adapters
from fleetctl.session.loop import ControlLoop
from fleetctl.session.run import run_fleet
from fleetctl.sinks.base import Sink
from fleetctl.sinks.reading import read_recording
from fleetctl.sinks.recorder import Recorder
from tools.natnet_streamer import NatNetStreamer


class Ticks(Sink):
    needs_distances = False

    def __init__(self):
        self.t, self.t_ns, self.late, self.number, self.v, self.holds = [], [], [], [], [], []

    def on_tick(self, rec):
        self.t.append(rec.t)
        self.t_ns.append(rec.t_ns)
        self.late.append(rec.lateness_s)
        self.number.append(rec.frame.frame_number)
        self.v.append(rec.v.copy())
        self.holds.append(rec.holds)


def paced(path, **update) -> object:
    fleet = parse_fleet(path.read_text())[0]
    sim = update.pop("sim", None)
    if sim:
        update["sim"] = fleet.sim.model_copy(update=sim)
    return fleet.model_copy(update={"pacing": "frames", **update})


def run_ticks(fleet, duration_s: float, clock=None) -> Ticks:
    """The fleet on the simulated adapters and ``clock`` (a SimClock by default)."""
    clock = clock or SimClock()
    ticks = Ticks()
    source, links, _, _ = open_adapters(fleet, clock, dry_run=True)
    loop = ControlLoop(fleet, source, links, clock, [ticks], log_events=False)
    with source:
        for link in links.values():
            link.connect()
        loop.run(duration_s)
    return ticks


def test_the_fleet_file_takes_frame_pacing_and_a_ceiling(sim8_path, tmp_path):
    text = sim8_path.read_text()
    paced_file = tmp_path / "paced.yaml"
    paced_file.write_text(text + "\npacing: frames\nmax_rate_hz: 240\n")
    out = CliRunner().invoke(main, ["check", "--fleet", str(paced_file)])
    assert "8 robots at the mocap's frames (expected at 100 Hz, at most 240 Hz)" in out.output
    assert parse_fleet(text)[0].pacing == "fixed"
    fleet = parse_fleet(text + "\npacing: frames\nmax_rate_hz: 240\n")[0]
    assert (fleet.pacing, fleet.max_rate_hz) == ("frames", 240.0)
    with pytest.raises(FleetError, match="pacing"):
        parse_fleet(text + "\npacing: every_frame\n")


def test_a_dry_run_ticks_at_each_simulated_frame_and_repeats_exactly(sim8_path):
    fleet = paced(sim8_path, rate_hz=120.0)
    a, b = run_ticks(fleet, 1.0), run_ticks(fleet, 1.0)
    period_ns = round(1e9 / 120)
    assert a.t_ns == [k * period_ns for k in range(len(a.t_ns))] and len(a.t_ns) == 121  # t = 0 … 1 s
    assert a.number == list(range(1, 122))  # every frame, once
    assert set(a.late) == {0.0}
    assert all(np.array_equal(x, y) for x, y in zip(a.v, b.v, strict=True))


def test_frames_faster_than_the_ceiling_are_coalesced_into_the_newest(sim8_path):
    fleet = paced(sim8_path, rate_hz=1000.0, max_rate_hz=250.0)
    ticks = run_ticks(fleet, 0.5)
    gaps = np.diff(ticks.t_ns)
    assert gaps.min() == gaps.max() == 4_000_000  # 250 ticks a second, no more
    # each tick uses the newest frame come by then (frame k + 1 arrives at k ms)
    assert ticks.number == [t // 1_000_000 + 1 for t in ticks.t_ns]


def test_lost_frames_stretch_the_interval_and_the_verdict_counts_time(sim8_path):
    fleet = paced(sim8_path, rate_hz=100.0, sim={"loss": 0.5})
    result = run_fleet(fleet, duration_s=2.0, sinks=[ticks := Ticks()], handle_signals=False)
    gaps = np.diff(ticks.t_ns)
    assert gaps.min() == 10_000_000 and gaps.max() > 10_000_000
    assert result.ticks == len(ticks.t) < 201  # fewer ticks than frames on the grid
    assert result.verdict.duration_s == ticks.t[-1]


class Stalling(PoseSourceBase):
    """The simulated mocap, silent after ``until_ns``: waits then run to their deadline."""

    def __init__(self, inner, clock, until_ns: int):
        super().__init__()
        self.inner, self.clock, self.until_ns = inner, clock, until_ns

    def _latest(self):
        return self.inner.latest()

    def wait_frame(self, deadline_ns: int) -> bool:
        if deadline_ns < self.until_ns:
            return self.inner.wait_frame(deadline_ns)
        self.clock.sleep_until(deadline_ns)
        return False

    def wake(self) -> None:
        self.inner.wake()


def test_without_frames_the_loop_ticks_at_the_pose_timeout_and_holds_the_robots(sim8_path):
    fleet = paced(sim8_path)
    clock, ticks = SimClock(), Ticks()
    source, links, _, _ = open_adapters(fleet, clock, dry_run=True)
    stalling = Stalling(source, clock, until_ns=500_000_000)
    loop = ControlLoop(fleet, stalling, links, clock, [ticks], log_events=False)
    with source:
        for link in links.values():
            link.connect()
        loop.run(1.5)
    floor_ns = round(fleet.safety.pose_timeout_s * 1e9)
    after = [k for k, t in enumerate(ticks.t_ns) if t >= 500_000_000]
    assert np.diff([ticks.t_ns[k] for k in after]).tolist() == [floor_ns] * (len(after) - 1)
    last = ticks.holds[-1]
    assert all(Hold.STALE_POSE in last.robot[rid] for rid in fleet.ids)  # late means held


class LateClock(SimClock):
    """A simulated clock whose waits wake ``delay_ns`` after their deadline."""

    def __init__(self, delay_ns: int):
        super().__init__()
        self.delay_ns = delay_ns

    def sleep_until(self, deadline_ns: int) -> None:
        if deadline_ns > self.now_ns():
            super().sleep_until(deadline_ns + self.delay_ns)


def test_lateness_is_measured_from_the_frames_arrival(sim8_path):
    ticks = run_ticks(paced(sim8_path), 0.5, clock=LateClock(1_000_000))
    period_ns = 10_000_000
    assert ticks.t_ns[1:] == [k * period_ns for k in range(1, len(ticks.t_ns))]  # due at each arrival
    assert ticks.late[1:] == [pytest.approx(1e-3, abs=1e-12)] * (len(ticks.late) - 1)


def test_a_source_that_cannot_signal_frames_is_refused(sim8_path):
    class Polled(PoseSourceBase):
        def _latest(self):
            return EMPTY_FRAME

    fleet = paced(sim8_path)
    clock = SimClock()
    _, links, _, _ = open_adapters(fleet, clock, dry_run=True)
    loop = ControlLoop(fleet, Polled(), links, clock, log_events=False)
    with pytest.raises(FleetError, match="pacing: frames needs a pose source that signals its frames"):
        loop.run(1.0)


def test_a_frame_paced_recording_recomputes_bit_for_bit_and_replays_as_paced(tmp_path, sim8_path):
    fleet = paced(sim8_path, rate_hz=120.0, sim={"loss": 0.3, "noise_m": 0.0005})
    path = tmp_path / "paced.mcap"
    run_fleet(fleet, sim8_path.read_text(), duration_s=3.0, sinks=[Recorder(path)], handle_signals=False)
    rec = read_recording(path)
    assert rec.fleet.pacing == "frames"
    again = recompute(rec)
    assert again.identical and again.ticks == len(rec.ticks)
    out = report(rec)
    assert out["pacing"] == "frames" and out["rate_hz"]["max"] == 360.0
    assert out["interval_ms"]["p50"] == pytest.approx(1e3 / 120, abs=1e-6)
    assert out["interval_ms"]["max"] > 2 * 1e3 / 120  # a lost frame stretched a tick
    printed = CliRunner().invoke(main, ["replay", str(path)]).output
    assert "paced by the frames, expected at 120 Hz, at most 360 Hz" in printed


def test_distributed_agents_refuse_frame_pacing(tmp_path, sim8_path):
    fleet_file = tmp_path / "paced.yaml"
    fleet_file.write_text(sim8_path.read_text() + "\npacing: frames\n")
    out = CliRunner().invoke(main, ["run", "--fleet", str(fleet_file), "--dry-run", "--agents"])
    assert out.exit_code == 2 and "pacing: frames is for central runs" in out.output
    out = CliRunner().invoke(main, ["agent", "--fleet", str(fleet_file), "--robot", "R1", "--dry-run"])
    assert out.exit_code == 2 and "pacing: frames is for central runs" in out.output


def test_the_mailbox_coalesces_and_wakes():
    box = FrameMailbox(EMPTY_FRAME)
    assert not box.wait(0.0)  # nothing new
    for number in (1, 2, 3):
        box.put(PoseFrame({}, number, number, number, {}))
    assert box.wait(0.0) and box.take().frame_number == 3  # the newest; older ones coalesced
    assert not box.wait(0.0)
    done: list[bool] = []
    waiter = threading.Thread(target=lambda: done.append(box.wait(600.0)))
    waiter.start()
    box.wake()
    waiter.join(60.0)
    assert done == [False]


def test_the_natnet_source_signals_each_new_frame_once():
    streamer = NatNetStreamer({"amigo1": 1}, lambda: {"amigo1": (0.5, 0.25, 0.1)}, rate_hz=120.0).start(stream=False)
    source = NatNetPoseSource({"server": "127.0.0.1", "command_port": streamer.command_port,
                               "local_address": "127.0.0.1", "multicast": False}, fake_context("amigo1"))
    try:
        source.start()
        now = time.monotonic_ns  # the source's clock
        assert not source.wait_frame(now() + 20_000_000)  # no stream, no frame
        streamer.resume_stream()
        assert source.wait_frame(now() + 600 * 10**9)
        first = source.latest()
        assert first.frame_number > 0 and first.bodies["amigo1"].valid
        assert source.wait_frame(now() + 600 * 10**9)  # the next one, not the same again
        assert source.latest().frame_number > first.frame_number
    finally:
        source.close()
        streamer.close()


def test_the_preflight_says_it_simulated_frame_paced_ticks(sim8_path):
    from fleetctl.session.preflight import simulate

    verdict = simulate(paced(sim8_path, rate_hz=120.0), duration_s=1.0)
    assert any("ticks paced by the frames" in note for note in verdict.notes)


def test_the_verdict_counts_saturation_in_seconds_whatever_the_intervals(sim8_path):
    from fleetctl.session.run import with_limits

    class Saturation(Sink):
        needs_distances = False

        def __init__(self):
            self.t, self.saturated = [], []

        def on_tick(self, rec):
            self.t.append(rec.t)
            self.saturated.append(np.asarray(rec.saturated, dtype=bool).copy())

    fleet = with_limits(paced(sim8_path, sim={"loss": 0.5}), 0.3, 2.0)
    seen = Saturation()
    result = run_fleet(fleet, duration_s=3.0, sinks=[seen], handle_signals=False)
    spans = np.diff(seen.t, prepend=seen.t[0] - 1.0 / fleet.rate_hz)  # a tick stands for its interval
    expected = (np.array(seen.saturated) * spans[:, None]).sum(axis=0)
    assert expected.max() > 0.5  # the limits bite, over unequal intervals
    got = [result.verdict.saturated_s[rid] for rid in fleet.ids]
    assert got == pytest.approx(expected.tolist(), abs=1e-9)


def test_a_real_time_frame_paced_run_recomputes_bit_for_bit(tmp_path, sim8_path):
    from fleetctl.session.run import with_limits

    fleet = with_limits(paced(sim8_path), 1.0, 6.0)
    path = tmp_path / "realtime.mcap"
    run_fleet(fleet, duration_s=0.5, realtime=True, sinks=[Recorder(path)], handle_signals=False)
    rec = read_recording(path)
    again = recompute(rec)
    assert again.identical and again.ticks == len(rec.ticks) > 1


def test_poses_from_a_recording_pace_the_ticks_at_its_frames(tmp_path, sim8_path):
    from fleetctl.config import Adapter

    fleet = paced(sim8_path, sim={"loss": 0.3})
    path = tmp_path / "source.mcap"
    recorded = Ticks()
    run_fleet(fleet, duration_s=1.0, sinks=[Recorder(path), recorded], handle_signals=False)
    replayed = Ticks()
    run_fleet(fleet, duration_s=1.0, sinks=[replayed], poses=Adapter(kind="replay", settings={"path": str(path)}),
              handle_signals=False)
    assert replayed.t_ns == recorded.t_ns  # a tick at each recorded frame's arrival
    assert replayed.number == recorded.number


def test_an_operator_stop_ends_a_wait_for_a_frame_at_once(sim8_path):
    from fleetctl.clock import MonotonicClock
    from fleetctl.reasons import End, Ending

    class Silent(PoseSourceBase):
        """A mocap that sends nothing; says when the loop waits on it."""

        def __init__(self):
            super().__init__()
            self.box, self.waiting = FrameMailbox(EMPTY_FRAME), threading.Event()

        def _latest(self):
            return self.box.take()

        def wait_frame(self, deadline_ns: int) -> bool:
            self.waiting.set()
            return self.box.wait((deadline_ns - clock.now_ns()) * 1e-9)

        def wake(self) -> None:
            self.box.wake()

    fleet = paced(sim8_path)
    fleet = fleet.model_copy(update={"safety": fleet.safety.model_copy(update={"pose_timeout_s": 600.0})})
    clock, source = MonotonicClock(), Silent()
    _, links, _, _ = open_adapters(fleet, clock, dry_run=True)
    for link in links.values():
        link.connect()
    loop = ControlLoop(fleet, source, links, clock, log_events=False)
    endings: list = []
    runner = threading.Thread(target=lambda: endings.append(loop.run(None)))
    runner.start()
    assert source.waiting.wait(60.0)
    loop.request_stop(Ending(End.OPERATOR, "q"))  # the floor is 600 s away: only the wake ends it
    runner.join(60.0)
    assert not runner.is_alive() and endings[0].end is End.OPERATOR and loop.ticks == 0


def test_over_natnet_and_aria_each_tick_follows_a_frame_or_a_bound():
    """The fake lab (NatNet streamer, AmigoBot emulators) on loopback, on the wall clock: every
    tick is due at its frame's arrival, or at the ceiling after the previous tick (a frame came
    sooner), or at the pose-timeout floor (no frame came); each uses a newer frame than the last."""
    import yaml

    from conftest import CONFIG
    from fleetctl.clock import MonotonicClock
    from tools.fakelab import FakeLab

    data = yaml.safe_load((CONFIG / "lab4.yaml").read_text())
    data.update(pacing="frames", rate_hz=120.0)
    lab = FakeLab(data, command_port=0, base_port=0, mocap_hz=120.0).start()
    try:
        fleet = parse_fleet(yaml.safe_dump(lab.fleet_data()), "<fake lab>")[0]
        clock, ticks, frames = MonotonicClock(), Ticks(), []
        source, links, _, _ = open_adapters(fleet, clock, dry_run=False)
        loop = ControlLoop(fleet, source, links, clock, [ticks], log_events=False)
        loop.sinks.append(type("Frames", (Sink,), {"on_tick": lambda self, rec: frames.append(rec.frame)})())
        with source:
            for link in links.values():
                link.connect()
            loop.run(1.5)
    finally:
        lab.close()
    assert len(ticks.t_ns) > 10
    ceiling, floor = loop.min_period_ns, loop.floor_ns
    for k in range(1, len(ticks.t_ns)):
        before, due, frame = ticks.t_ns[k - 1], ticks.t_ns[k], frames[k]
        if due == before + floor:
            continue  # no frame within the pose timeout: a tick all the same
        assert due == max(frame.receive_ns, before + ceiling)
        assert frame.frame_number > frames[k - 1].frame_number


def test_compare_sim_sets_each_recorded_tick_beside_the_simulation_at_its_time(tmp_path, sim8_path):
    """Lost frames make the recorded ticks uneven; the simulation's are even: compared by time,
    not by tick number (by number, tick k of the recording is far later than the simulation's)."""
    from fleetctl.audit.compare import compare_sim

    path = tmp_path / "uneven.mcap"
    run_fleet(paced(sim8_path, sim={"loss": 0.3}), duration_s=4.0, sinks=[Recorder(path)], handle_signals=False)
    c = compare_sim(read_recording(path))
    assert max(c.max_deviation_m.values()) < 0.05  # by tick number: 0.53 m

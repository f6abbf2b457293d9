"""No robot in two places: ``fleetctl replay`` flags a robot recorded farther from its
previous pose than its speed allows, and fails its verdict; a clean run, rows recorded as
missing, lost frames and mocap noise are not flagged.

Every recording is a real dry run of config/sim8.yaml written by the project's Recorder. A
robot in two places is recorded as a distributed run's defect did: the Recorder is fed the
run's TickRecords with R3's pose alternating, tick after tick, between where it is and 2 m
to its side. sim8's claims are set to a 2 s run's scale (0.5 m), so that every claim of a
clean run holds and a failed replay fails for the jump alone.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from conftest import CONFIG

from fleetctl.audit.jumps import CLAIM, COMMAND_MARGIN, FLOOR_M
from fleetctl.sinks.reading import read_recording
from fleetctl.audit.recording import series
from fleetctl.audit.report import audit, verdict
from fleetctl.cli import main
from fleetctl.config import load_fleet_with_source, parse_fleet
from fleetctl.session.run import run, run_fleet, with_limits
from fleetctl.sinks.recorder import Recorder

DURATION_S = 2.0
TICKS = 201  # 2 s at 100 Hz: ticks 0 to 200
ROBOT, ROW = "R3", 2
OFFSET = np.array([2.0, 0.0])  # m: the second place, 2 m from the first
LATE_NS = 9_500_000


@pytest.fixture(scope="module")
def fleet_file(tmp_path_factory):
    """sim8 with its claims at a 2 s run's scale (its errors are 0.1–0.2 m at 2 s)."""
    data = yaml.safe_load((CONFIG / "sim8.yaml").read_text())
    data["claims"] = {"transient_s": 10, "tracking_m": 0.5, "formation_m": 0.5, "containment_m": 0.5}
    path = tmp_path_factory.mktemp("fleet") / "sim8-2s.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


class Altered(Recorder):
    """The project's Recorder, fed each tick with R3's row as ``alter(tick, pose, front)``
    returns it (pose, front, pose_valid); keeps R3's true rows and each tick's t."""

    def __init__(self, path, alter):
        super().__init__(path)
        self.alter, self.t, self.axis, self.front = alter, [], [], []

    def on_tick(self, record):
        pose, front, valid = record.pose.copy(), record.front.copy(), record.pose_valid.copy()
        self.t.append(record.t)
        self.axis.append(pose[ROW, :2].copy())
        self.front.append(front[ROW].copy())
        pose[ROW], front[ROW], valid[ROW] = self.alter(record.tick, pose[ROW], front[ROW])
        super().on_tick(dataclasses.replace(record, pose=pose, front=front, pose_valid=valid))


def _run_altered(fleet_file, path, alter, limits=None):
    fleet, text = load_fleet_with_source(fleet_file)
    if limits is not None:
        fleet = with_limits(fleet, *limits)
    sink = Altered(path, alter)
    result = run_fleet(fleet, text, duration_s=DURATION_S, sinks=[sink])
    return result, sink


def _alternating(tick, pose, front):
    """Odd ticks 2 m to the side: the robot in two places, tick after tick."""
    shift = OFFSET if tick % 2 else 0.0
    return np.r_[pose[:2] + shift, pose[2]], front + shift, True


def _replay(*args):
    return CliRunner().invoke(main, ["replay", *map(str, args)])


def test_a_clean_run_has_no_jump_and_replays_to_the_runs_verdict(fleet_file, tmp_path):
    path = tmp_path / "clean.mcap"
    result = run(fleet_file, dry_run=True, duration_s=DURATION_S, record=path)
    assert result.verdict.ok, [c for c in result.verdict.claims if not c.holds]
    v, jumps = audit(read_recording(path))
    assert jumps.ok and jumps.robots == {}
    assert jumps.tolerance_m == {"axis": FLOOR_M, "front": FLOOR_M}  # sim8 has no simulated noise
    assert v.to_dict() == result.verdict.to_dict()  # no claim added to a clean recording's verdict
    out = _replay(path)
    assert out.exit_code == 0, out.output
    assert "pose jumps: none found" in out.output and CLAIM not in out.output
    data = json.loads(_replay(path, "--json").output)
    assert data["jumps"] == {"ok": True, "tolerance_m": {"axis": FLOOR_M, "front": FLOOR_M}, "robots": {}}


@pytest.mark.parametrize("limits", [None, (0.1, 0.5)], ids=["unlimited", "limited"])
def test_a_robot_in_two_places_is_flagged_and_fails_the_replay(fleet_file, tmp_path, limits):
    path = tmp_path / "two-places.mcap"
    result, sink = _run_altered(fleet_file, path, _alternating, limits)
    run_failed = [c.name for c in result.verdict.claims if not c.holds]
    if limits is None:  # the run holds its claims: only its recording has R3 in two places
        assert run_failed == []
    # every recorded step of R3, from its true rows: the jumps expected
    shift = np.array([OFFSET if k % 2 else np.zeros(2) for k in range(TICKS)])
    steps = {p: np.hypot(*np.diff(np.array(true) + shift, axis=0).T) for p, true in
             (("axis", sink.axis), ("front", sink.front))}
    point = max(steps, key=lambda p: steps[p].max())
    k = int(np.argmax(steps[point]))

    rec = read_recording(path)
    v, jumps = audit(rec)
    assert list(jumps.robots) == [ROBOT]
    j = jumps.robots[ROBOT]
    assert j.ticks == TICKS - 1  # every tick after the first
    assert j.largest_m == pytest.approx(steps[point][k], abs=1e-12) and 1.9 < j.largest_m < 2.1
    assert j.point == point and j.t == pytest.approx(sink.t[k + 1], abs=1e-12)
    assert j.elapsed_s == pytest.approx(0.01) and j.tolerance_m == FLOOR_M
    assert j.bound_m == pytest.approx(j.speed_m_s * j.elapsed_s + j.tolerance_m) and j.bound_m < 0.1
    # the speed bound: the largest ‖u‖ so far with its margin, within the limits (v_max for the
    # axis, √(v_max² + (l w_max)²) for the front point); the law's a-priori bound is 249 m/s here
    limit = math.inf if limits is None else 0.1 if point == "axis" else math.hypot(0.1, 0.15 * 0.5)
    u_so_far = np.hypot(*series(rec).u[: k + 2, ROW].T).max()
    assert j.speed_m_s == pytest.approx(min(limit, COMMAND_MARGIN * u_so_far), rel=1e-12)
    assert limits is None or j.speed_m_s == pytest.approx(limit, rel=1e-12)  # limited: the limits bind
    # the verdict `run --agents` prints is the audit's too: the claim fails there
    assert not verdict(read_recording(path)).ok
    assert [c.name for c in v.claims if not c.holds] == [*run_failed, CLAIM]

    out = _replay(path)
    assert out.exit_code == 3, out.output
    assert f"[FAIL] {CLAIM}: {ROBOT} {TICKS - 1} ticks, largest {j.largest_m:.3f} m ({point}) at t = {j.t:.2f} s" \
        in out.output
    assert f"verdict: a claim FAILED ({', '.join([*run_failed, CLAIM])})" in out.output
    assert f"  {ROBOT}     {TICKS - 1} ticks, largest" in out.output  # the report's own line
    data = json.loads(_replay(path, "--json").output)
    assert data["jumps"]["ok"] is False and list(data["jumps"]["robots"]) == [ROBOT]
    assert data["jumps"]["robots"][ROBOT]["largest_m"] == j.largest_m and data["verdict"]["ok"] is False


class Bunched(Recorder):
    """The project's Recorder, fed tick starts as a starved host's: every odd tick starts
    9.5 ms late, 0.5 ms before the next one; the poses were captured every 10 ms as ever."""

    def on_tick(self, record):
        super().on_tick(dataclasses.replace(record, now_ns=record.now_ns + LATE_NS * (record.tick % 2)))


def test_bunched_ticks_are_judged_by_the_poses_capture_times(fleet_file, tmp_path):
    path = tmp_path / "bunched.mcap"
    fleet, text = load_fleet_with_source(fleet_file)
    run_fleet(fleet, text, duration_s=DURATION_S, sinks=[Bunched(path)])
    rec = read_recording(path)
    s = series(rec)
    assert np.diff(s.now_ns).min() == 10_000_000 - LATE_NS  # ticks 0.5 ms apart
    # from an odd tick to the next, a front point moved farther than 0.5 ms allows
    step = np.hypot(*np.moveaxis(np.diff(s.front, axis=0), -1, 0))[1::2]  # tick 2k+1 to 2k+2
    in_half_a_ms = COMMAND_MARGIN * np.hypot(*np.moveaxis(s.u, -1, 0)).max(axis=0) * 0.0005 + FLOOR_M
    assert (step > in_half_a_ms).any()
    _, jumps = audit(rec)
    assert jumps.ok, jumps.robots


def _missing(tick, pose, front):
    """R3's row recorded as missing: a NaN pose (marked invalid, then not), or an invalid
    pose at the origin (a body never seen)."""
    if 50 <= tick < 80:
        return np.full(3, math.nan), front, False
    if 120 <= tick < 130:
        return np.zeros(3), front, False
    if 160 <= tick < 170:
        return np.full(3, math.nan), front, True
    return pose, front, True


def test_rows_recorded_as_missing_are_skipped_not_flagged(fleet_file, tmp_path):
    path = tmp_path / "missing.mcap"
    _, sink = _run_altered(fleet_file, path, _missing)
    rec = read_recording(path)
    s = series(rec)
    assert np.isnan(s.pose[50:80, ROW]).all() and not s.pose_valid[120:130, ROW].any()
    # across each gap R3 moved farther than one tick allows: compared over one tick, it would be flagged
    one_tick = COMMAND_MARGIN * np.hypot(*s.u[:, ROW].T).max() / rec.fleet.rate_hz + FLOOR_M
    axis = np.array(sink.axis)
    assert all(np.hypot(*(axis[b] - axis[a - 1])) > one_tick for a, b in ((50, 80), (160, 170)))
    _, jumps = audit(rec)
    assert jumps.ok, jumps.robots
    out = _replay(path)
    assert out.exit_code == 0 and "pose jumps: none found" in out.output, out.output


class Frameless(Recorder):
    """The project's Recorder, fed ticks without their pose frame: a recording that does not
    say when its poses were captured."""

    def on_tick(self, record):
        super().on_tick(dataclasses.replace(record, frame=None))


def test_lost_frames_and_mocap_noise_are_not_jumps(tmp_path):
    """Frames lost (a pose held for ticks, then a fresh one) and 5 mm of noise: the held
    pose is one measurement, compared over the whole time, whether or not the recording
    says when it was captured; the noise is in the tolerance."""
    data = yaml.safe_load((CONFIG / "sim8.yaml").read_text())
    data["sim"].update(loss=0.6, noise_m=0.005, noise_rad=0.005, seed=3)
    fleet = parse_fleet(yaml.safe_dump(data))[0]
    paths = tmp_path / "lossy.mcap", tmp_path / "frameless.mcap"
    run_fleet(fleet, duration_s=DURATION_S, sinks=[Recorder(paths[0]), Frameless(paths[1])])
    for path, ages_known in zip(paths, (True, False)):
        rec = read_recording(path)
        s = series(rec)
        assert np.isfinite(s.frame_age_s).all() == ages_known and np.isnan(s.frame_age_s).all() != ages_known
        held = (s.pose[1:, :, :2] == s.pose[:-1, :, :2]).all(axis=-1)
        assert held.mean() > 0.5  # frames were lost
        step = np.hypot(*np.moveaxis(np.diff(s.pose[:, :, :2], axis=0), -1, 0))
        one_tick = COMMAND_MARGIN * np.hypot(*np.moveaxis(s.u, -1, 0)).max(axis=0) / rec.fleet.rate_hz + FLOOR_M
        assert (step > one_tick).any()  # a fresh pose after lost frames moved more than one tick allows
        _, jumps = audit(rec)
        assert jumps.ok, (path.name, jumps.robots)
        assert jumps.tolerance_m["axis"] == pytest.approx(FLOOR_M + 10 * 0.005)

"""The replay pose source: a recording's frames drive ``run --poses-from`` on the run's clock."""

from __future__ import annotations

import pydantic
import pytest
import yaml
from click.testing import CliRunner

from fleetctl import AdapterContext, PoseSourceError, SimClock
from fleetctl.sinks.reading import read_recording
from fleetctl.cli import main
from fleetctl.config import parse_fleet
from fleetctl.registry import POSE_SOURCE_GROUP, load_adapter
from fleetctl.session.run import run_fleet
from fleetctl.sinks.recorder import Recorder

PERIOD_NS = 10_000_000  # 100 Hz


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from conftest import CONFIG

    path = tmp_path_factory.mktemp("source") / "sim8.mcap"
    text = (CONFIG / "sim8.yaml").read_text()
    # small chunks: a file cut in half keeps complete ones, however fast the run went
    run_fleet(parse_fleet(text)[0], text, dry_run=True, duration_s=3.0, sinks=[Recorder(path, chunk_size=32 * 1024)])
    return path


@pytest.fixture
def fleet(sim8_path):
    return parse_fleet(sim8_path.read_text())[0]


def _source(fleet, path, clock, **settings):
    cls = load_adapter(POSE_SOURCE_GROUP, "replay")
    return cls({"path": str(path), **settings}, AdapterContext(fleet=fleet, clock=clock))


def test_settings_are_validated_and_extra_keys_refused():
    cls = load_adapter(POSE_SOURCE_GROUP, "replay")
    assert cls.Settings.model_validate({"path": "x.mcap"}).path == "x.mcap"
    with pytest.raises(pydantic.ValidationError):
        cls.Settings.model_validate({"path": "x.mcap", "speed": 2})
    with pytest.raises(pydantic.ValidationError):
        cls.Settings.model_validate({})


def test_frames_come_on_the_runs_clock_with_their_recorded_ages(recorded, fleet):
    rec = read_recording(recorded)
    clock = SimClock(start_ns=5 * 10**9)  # another clock origin than the recording's
    with _source(fleet, recorded, clock) as source:
        first = source.latest()
        assert first.frame_number == rec.frames[0]["frame_number"]
        assert first.capture_ns - clock.now_ns() == rec.frames[0]["capture_ns"] - rec.timing[0]["t_ns"]
        clock.advance(50 * PERIOD_NS + PERIOD_NS // 2)  # half-way between ticks 50 and 51
        frame = source.latest()
        assert frame.frame_number == rec.frames[50]["frame_number"]
        body = next(b for b in rec.frames[50]["bodies"] if b["name"] == "R3")
        assert (frame.bodies["R3"].x, frame.bodies["R3"].y, frame.bodies["R3"].theta) == (body["x"], body["y"], body["theta"])
        clock.advance(60 * 10**9)  # past the end: the last frame, ageing
        last = source.latest()
        assert last.frame_number == rec.frames[max(rec.frames)]["frame_number"]
        assert source.status()["exhausted"] and source.status()["total"] == len(rec.frames)


def test_start_s_skips_into_the_recording(recorded, fleet):
    rec = read_recording(recorded)
    with _source(fleet, recorded, SimClock(), start_s=1.0) as source:
        assert source.latest().frame_number == rec.frames[100]["frame_number"]


def test_a_run_driven_by_a_recording_sends_the_recorded_commands(recorded, tmp_path, sim8_path):
    """Open loop on the same fleet: the same frames at the same ticks give the same commands."""
    again = tmp_path / "again.mcap"
    args = ["run", "--fleet", str(sim8_path), "--dry-run", "--duration", "3", "--poses-from", str(recorded),
            "--record", str(again)]
    out = CliRunner().invoke(main, args)
    assert out.exit_code in (0, 3), out.output
    a, b = read_recording(recorded), read_recording(again)
    assert b.run_metadata["pose_source"] == "replay"
    assert a.ticks == b.ticks
    for k in a.ticks:
        assert [(r["v"], r["w"]) for r in a.states[k]["robots"]] == [(r["v"], r["w"]) for r in b.states[k]["robots"]], k


def test_bodies_missing_from_the_recording_are_refused(recorded, sim8_path):
    data = yaml.safe_load(sim8_path.read_text())
    data["robots"][0]["body"] = "ghost"
    fleet = parse_fleet(yaml.safe_dump(data))[0]
    with pytest.raises(PoseSourceError, match="ghost"):
        _source(fleet, recorded, SimClock()).start()


def test_a_torn_recording_still_drives_a_run(recorded, fleet, tmp_path):
    torn = tmp_path / "torn.mcap"
    data = recorded.read_bytes()
    torn.write_bytes(data[: len(data) // 2])
    with _source(fleet, torn, SimClock()) as source:
        assert source.latest().bodies["R1"].valid
        status = source.status()
        assert status["torn"] and 0 < status["total"] < len(read_recording(recorded).frames)

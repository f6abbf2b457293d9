"""``fleetctl replay``: the verdict and metrics of a recording, its plots, and the control
law run again on its pose frames (bit for bit, and a changed command is found)."""

from __future__ import annotations

import json
import struct

import pytest
from click.testing import CliRunner
from google.protobuf import (
    descriptor_pb2,
    descriptor_pool,
    json_format,
    message_factory,
)
from mcap.reader import make_reader
from mcap.writer import Writer

from fleetctl.audit.plots import PLOTS
from fleetctl.audit.recompute import recompute
from fleetctl.sinks.reading import read_recording
from fleetctl.audit.report import report, verdict
from fleetctl.cli import main
from fleetctl.errors import FleetError, LinkError
from fleetctl.session.run import run, run_fleet
from fleetctl.sinks.base import Sink
from fleetctl.sinks.reading import reader
from fleetctl.sinks.recorder import Recorder
from fleetctl.sinks.schemas import PROTOBUF_CHANNELS, STATE_TOPIC

TICKS = 1201


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from conftest import CONFIG

    path = tmp_path_factory.mktemp("replay") / "sim8.mcap"
    result = run(CONFIG / "sim8.yaml", dry_run=True, duration_s=12.0, record=path)
    return path, result


def _replay(*args: str):
    return CliRunner().invoke(main, ["replay", *map(str, args)])


def _exit_for(v) -> int:
    return 0 if v.ok else 3


# ---------------------------------------------------------------- the report


def test_replay_prints_the_verdict_and_the_audit_figures(recorded):
    path, result = recorded
    out = _replay(path)
    assert out.exit_code == _exit_for(result.verdict), out.output
    text = out.output
    for expected in (
        "complete",
        "session: sim8, dry run, poses sim, links sim",
        "robots: R1 (follower), R2 (follower), R3 (follower), R4 (follower), R5 (leader)",
        f"ticks: {TICKS} (0–{TICKS - 1}), none missing; recorder dropped 0",
        "duration 12.00 s; rate 100.00 Hz achieved (nominal 100 Hz)",
        "lateness p50/p90/p99/max",
        "control saturation",
        "tracking error (main leader)",
        "formation error R5",
        "formation error R7",
        "follower R4",
        "minimum distance",
        "claims:",
        f"events ({len(result.verdict.events) + 1}):",
        "stop: duration",
    ):
        assert expected in text, expected
    v = result.verdict
    assert f"{v.min_distance:.4f} m at t = {v.min_distance_t:.2f} s ({v.min_distance_pair[0]}–{v.min_distance_pair[1]})" in text


def test_the_replayed_verdict_is_the_runs(recorded):
    path, result = recorded
    assert verdict(read_recording(path)).to_dict() == result.verdict.to_dict()


def test_json_holds_the_same_figures(recorded):
    path, result = recorded
    out = _replay(path, "--json")
    assert out.exit_code == _exit_for(result.verdict), out.output
    data = json.loads(out.output)
    assert data["complete"] is True and data["truncation"] is None
    assert data["ticks"] == {"recorded": TICKS, "first": 0, "last": TICKS - 1, "missing": 0, "recorder_dropped": 0}
    assert data["rate_hz"] == {"nominal": 100.0, "achieved": pytest.approx(100.0)}
    assert data["verdict"]["min_distance"] == result.verdict.min_distance
    assert data["verdict"]["formation_final"] == result.verdict.formation_final
    assert data["verdict"]["followers_inside_since"] == result.verdict.followers_inside_since
    assert [r["id"] for r in data["robots"]] == [f"R{k}" for k in range(1, 9)]
    assert data["events"][-1]["kind"] == "stop" and data["stop_reason"] == "duration"
    assert data["channels"][STATE_TOPIC] == {"schema": "fleetctl.FleetState", "messages": TICKS}


def test_plots_are_four_real_pngs(recorded, tmp_path):
    path, _ = recorded
    out = _replay(path, "--plots", tmp_path / "plots")
    assert "plots:" in out.output
    for name in PLOTS:
        data = (tmp_path / "plots" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
        width, height = struct.unpack(">II", data[16:24])  # IHDR
        assert width >= 600 and height >= 400 and len(data) > 20_000, (name, width, height, len(data))


# ---------------------------------------------------------------- recompute


def test_recompute_reproduces_every_command_bit_for_bit(recorded):
    path, result = recorded
    out = _replay(path, "--recompute")
    assert out.exit_code == _exit_for(result.verdict), out.output
    assert f"recompute: {TICKS} ticks, {TICKS * 8} commands through the control law: identical" in out.output
    data = json.loads(_replay(path, "--recompute", "--json").output)["recompute"]
    assert data["identical"] and data["differing"] == 0 and data["ticks"] == TICKS


def _protobuf_editor(schema, edit, topic):
    """bytes → bytes: a protobuf message of ``schema`` decoded, edited as a dict, encoded
    again by the protobuf library (field names as in the schema)."""
    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(file)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    decode = reader(schema.name, schema.data)
    return lambda data: json_format.ParseDict(edit(topic, decode(data)), cls()).SerializeToString()


def _rewrite(src, dst, edit) -> None:
    """Copy a recording, passing every fleetctl message through ``edit(topic, message)``
    (Foxglove's own channels are copied as they are)."""
    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        summary = reader.get_summary()
        writer = Writer(out)
        writer.start()
        schema_ids = {s.id: writer.register_schema(s.name, s.encoding, s.data) for s in summary.schemas.values()}
        channel_ids = {
            c.id: writer.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id])
            for c in summary.channels.values()
        }
        for a in reader.iter_attachments():
            writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, m.metadata)
        editors = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            data = message.data
            if channel.message_encoding == "json":
                data = json.dumps(edit(channel.topic, json.loads(data))).encode()
            elif channel.topic in PROTOBUF_CHANNELS:
                if channel.id not in editors:
                    editors[channel.id] = _protobuf_editor(summary.schemas[channel.schema_id], edit, channel.topic)
                data = editors[channel.id](data)
            writer.add_message(channel_ids[channel.id], message.log_time, data, message.publish_time)
        writer.finish()


def test_an_altered_command_is_reported_at_its_robot_and_tick(recorded, tmp_path):
    path, _ = recorded
    altered = tmp_path / "altered.mcap"

    def edit(topic, msg):
        if topic == STATE_TOPIC and msg["tick"] == 150:
            msg["robots"][2]["v"] += 1e-9  # R3
        return msg

    _rewrite(path, altered, edit)
    out = _replay(altered, "--recompute")
    assert out.exit_code == 3, out.output
    assert "1 differ" in out.output and "R3     1 ticks from tick 150" in out.output
    assert "tick 150 (t = 1.500 s) R3" in out.output
    again = recompute(read_recording(altered))
    assert not again.identical and again.differing == 1
    assert (again.first[0].tick, again.first[0].robot) == (150, "R3")
    assert again.first[0].recorded[0] - again.first[0].recomputed[0] == pytest.approx(1e-9, rel=1e-3)
    assert {r for r, s in again.per_robot.items() if s["differing_ticks"]} == {"R3"}


def test_a_lost_link_and_an_operator_resume_replay_exactly(tmp_path, sim8_path):
    """Sends that fail for a while, then the operator's resume: the gate's events and the
    commands, all reproduced (neither the failures nor the confirmation are in a tick)."""
    from fleetctl.config import parse_fleet

    class Failing:
        """R3's sim link: sends 301 to 350 fail (its status stays healthy)."""

        def __init__(self, inner):
            self.inner, self.robot_id, self.sends = inner, inner.robot_id, 0

        def send(self, v, w):
            self.sends += 1
            if 300 < self.sends <= 350:
                raise LinkError("write failed", self.robot_id)
            self.inner.send(v, w)

        def __getattr__(self, name):
            return getattr(self.inner, name)

    class Operator(Sink):
        """Confirms R3's resume during tick 400, as a telemetry command would."""

        def __init__(self):
            self.loop = None

        def on_tick(self, rec):
            if rec.tick == 400:
                self.loop.safety.confirm_resume("R3")

    operator = Operator()

    def attach(loop):
        loop.links["R3"] = Failing(loop.links["R3"])
        operator.loop = loop

    path = tmp_path / "lost.mcap"
    fleet = parse_fleet(sim8_path.read_text())[0]
    run_fleet(fleet, duration_s=5.0, sinks=[Recorder(path), operator], on_loop=attach)
    rec = read_recording(path)
    lost = [e for e in rec.events if e["kind"] == "link_lost"]
    assert lost and lost[0]["robots"] == ["R3"] and lost[0]["tick"] == 301  # send 301 (tick 300) failed
    resumed = [e for e in rec.events if e["kind"] == "resume" and e["robots"] == ["R3"]]
    assert resumed and resumed[0]["tick"] == 401
    out = _replay(path, "--recompute")
    assert "link_lost: robot link lost [R3]" in out.output
    assert "identical to the recorded ones, bit for bit" in out.output, out.output


# ---------------------------------------------------------------- torn files


def test_a_torn_recording_is_read_up_to_the_break(recorded, tmp_path):
    path, _ = recorded
    torn = tmp_path / "torn.mcap"
    data = path.read_bytes()
    torn.write_bytes(data[: len(data) * 6 // 10])
    rec = read_recording(torn)
    assert not rec.complete and "no summary" in rec.truncation
    assert 100 < len(rec.ticks) < TICKS and rec.ticks == list(range(len(rec.ticks)))
    assert report(rec)["ticks"]["missing"] == 0
    assert recompute(rec).identical  # what is left replays exactly
    out = _replay(torn, "--recompute")
    assert "TRUNCATED" in out.output and "identical" in out.output
    assert out.exit_code == 6, out.output  # a cut file is never "ok", whatever its verdict
    as_json = _replay(torn, "--json")
    assert as_json.exit_code == 6 and json.loads(as_json.stdout)["complete"] is False


def test_a_file_that_is_not_a_recording_fails_in_one_line(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(FleetError, match="not an MCAP file"):
        read_recording(junk)
    out = _replay(junk)
    assert out.exit_code == 1 and out.output.startswith("error: RecordingError:")
    for path in (junk, tmp_path / "missing.mcap"):
        out = _replay(path, "--json")
        assert out.exit_code == 1
        error = json.loads(out.stdout)["error"]  # a script parsing stdout gets JSON, not text
        assert error["type"] in ("RecordingError", "FileNotFoundError") and error["message"]


@pytest.mark.soak  # the whole article through the command line, plots included: `pytest -m soak`
def test_the_articles_simulation_recorded_and_audited(tmp_path, sim8_path):
    """The whole 72 s of sim8: run, record, replay with recompute and plots, as a user would."""
    from click.testing import CliRunner

    record, plots = tmp_path / "sim8.mcap", tmp_path / "plots"
    ran = CliRunner().invoke(main, ["run", "--fleet", str(sim8_path), "--dry-run", "--record", str(record)])
    assert ran.exit_code == 0, ran.output
    assert f"recorded to {record}" in ran.output
    out = CliRunner().invoke(main, ["replay", str(record), "--recompute", "--plots", str(plots)])
    assert out.exit_code == 0, out.output
    assert "complete" in out.output and "every claim holds" in out.output
    assert "7201 ticks" in out.output and "0.2446 m" in out.output
    assert "identical to the recorded ones, bit for bit" in out.output
    for name in ("trajectories", "errors", "controls", "distances"):
        png = (plots / f"{name}.png").read_bytes()
        assert png.startswith(b"\x89PNG") and len(png) > 20_000

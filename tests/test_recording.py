"""The MCAP recorder: every channel decoded with the schema it declares (Foxglove's own
channels with the SDK's protobuf schemas, read by a decoder built from the file alone),
raw inputs, metadata, a recording of the former JSON-only format still replayed bit for
bit, a full queue that drops (and counts) instead of blocking a real-time loop, and a
writer process that imports nothing of the session, audit, agents, command line or adapters."""

from __future__ import annotations

import dataclasses
import json
import math
import pickle
import re
import struct
import time

import jsonschema
import numpy as np
import pytest
import yaml
from conftest import ROOT
from mcap.reader import make_reader
from protobuf_schema import Schema, SchemaError

from fleetctl.audit.recompute import recompute
from fleetctl.sinks.reading import read_recording
from fleetctl.config import Fleet, parse_fleet
from fleetctl.errors import FleetError
from fleetctl.reasons import End, Ending, Hold
from fleetctl.session.run import run, run_fleet
from fleetctl.records import Event
from fleetctl.sinks import protobuf
from fleetctl.sinks import schemas as recording
from fleetctl.sinks.base import Sink
from fleetctl.sinks.messages import StateEncoder
from fleetctl.sinks.packed import TickBatch, pack, pack_status
from fleetctl.sinks.reading import reader
from fleetctl.sinks.recorder import Recorder
from fleetctl.sinks.schemas import (
    CHANNELS,
    FLEET_STATE_SCHEMA,
    FOXGLOVE_CHANNELS,
    JSON_CHANNELS,
    PROTOBUF_CHANNELS,
    fleet_state,
)

DURATION_S = 72.0
TICKS = 7201  # 72 s at 100 Hz, ticks 0..7200
LEGACY = ROOT / "tests" / "data" / "legacy-sim8-1.5s.mcap"


def batch_of(records, dropped: int = 0, status: bool = False) -> TickBatch:
    """The ticks as the writer process gets them: packed by the loop's side, unpickled."""
    items = []
    for r in records:
        statuses = pickle.loads(pack_status(r.link_status, r.source_status))[1:] if status else None
        items.append([*pickle.loads(pack(r, dropped))[1:], statuses])
    return TickBatch(len(records[0].v), items)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """The article's simulation, 72 s, every message of every channel as the file holds it."""
    from conftest import CONFIG

    path = tmp_path_factory.mktemp("rec") / "sim8.mcap"
    result = run(CONFIG / "sim8.yaml", dry_run=True, duration_s=DURATION_S, record=path)
    with path.open("rb") as f:  # the mcap library's own reader, no decoder plugin
        reader = make_reader(f)
        summary = reader.get_summary()
        raw: dict[str, list] = {}
        for schema, channel, message in reader.iter_messages():
            raw.setdefault(channel.topic, []).append((message.log_time, message.data))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    messages: dict[str, list] = {}
    for topic, items in raw.items():
        s = schemas[topic]
        if s.encoding == "jsonschema":
            messages[topic] = [(t, json.loads(d)) for t, d in items]
        else:
            decoder = Schema(s.data)
            messages[topic] = [(t, decoder.decode(s.name, d)) for t, d in items]
    return dict(path=path, result=result, summary=summary, messages=messages, meta=meta, attachments=attachments,
                schemas=schemas)


# ---------------------------------------------------------------- channels


def test_the_reader_lists_every_channel_with_its_schema(recorded):
    summary = recorded["summary"]
    listed = {c.topic: c for c in summary.channels.values()}
    assert set(listed) == set(CHANNELS)
    for topic, name in CHANNELS.items():
        channel, schema = listed[topic], summary.schemas[listed[topic].schema_id]
        assert schema.name == name
        if topic in JSON_CHANNELS:
            assert (channel.message_encoding, schema.encoding) == ("json", "jsonschema")
            assert json.loads(schema.data) == JSON_CHANNELS[topic][1]
        elif topic in PROTOBUF_CHANNELS:
            assert (channel.message_encoding, schema.encoding) == ("protobuf", "protobuf")
            assert schema.data == protobuf.descriptor_set()
        else:
            assert (channel.message_encoding, schema.encoding) == ("protobuf", "protobuf")
            assert name in Schema(schema.data).types  # a FileDescriptorSet holding the type
        assert summary.statistics.channel_message_counts[channel.id] > 0, topic


def test_every_foxglove_message_decodes_with_its_declared_schema(recorded):
    """All messages of all Foxglove channels, strictly (the fixture decoded them), and
    stamped with the tick's time."""
    msgs = recorded["messages"]
    for topic in FOXGLOVE_CHANNELS:
        assert msgs[topic], topic
        for log_time, message in msgs[topic]:
            stamps = [message.get("timestamp")] if "timestamp" in message else []
            stamps += [t.get("timestamp") for t in message.get("transforms", [])]
            stamps += [e.get("timestamp") for e in message.get("entities", [])]
            for stamp in filter(None, stamps):
                ns = stamp.get("seconds", 0) * 10**9 + stamp.get("nanos", 0)
                if topic not in (recording.ROBOTS_TOPIC, recording.REFERENCE_TOPIC):
                    assert ns == log_time, topic  # stamped with the tick's time


def _filled(node):
    """A decoded message with the fields protobuf leaves out at zero written as 0.0."""
    if isinstance(node, dict):
        out = {k: _filled(v) for k, v in node.items()}
        if {"x", "y", "z", "w"} & set(out):  # a Vector3 or Quaternion
            out = {"x": 0.0, "y": 0.0, "z": 0.0} | out
        return out
    return [_filled(v) for v in node] if isinstance(node, list) else node


@pytest.mark.parametrize("t_ns", [0, 999, 10**9, 123_456_789_012_345])
def test_transforms_encoded_from_templates_are_what_the_sdk_encodes(short_run, t_ns):
    """Every timestamp length (its varints vary): the SDK's own message, field for field."""
    from foxglove.messages import (
        FrameTransform,
        FrameTransforms,
        Pose,
        PosesInFrame,
        Quaternion,
        Timestamp,
        Vector3,
    )

    from fleetctl.sinks.foxglove import ViewEncoder

    info, records = short_run
    rec = records[-1]
    ours = ViewEncoder(info.ids, info.roles)
    stamp = Timestamp(*divmod(t_ns, 10**9))
    half = 0.5 * rec.pose[:, 2]
    sdk_tf = FrameTransforms(transforms=[
        FrameTransform(timestamp=stamp, parent_frame_id="world", child_frame_id=rid,
                       translation=Vector3(x=p[0], y=p[1], z=0.0), rotation=Quaternion(x=0.0, y=0.0, z=math.sin(h), w=math.cos(h)))
        for rid, p, h in zip(info.ids, rec.pose, half)])
    sdk_front = PosesInFrame(timestamp=stamp, frame_id="world", poses=[
        Pose(position=Vector3(x=f[0], y=f[1], z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=math.sin(h), w=math.cos(h)))
        for f, h in zip(rec.front, half)])
    (tf,) = ours.frame_transforms([t_ns], rec.pose[None])
    (front,) = ours.poses_in_frame([t_ns], rec.front[None], rec.pose[None, :, 2])
    for name, mine, theirs in (("foxglove.FrameTransforms", tf, sdk_tf), ("foxglove.PosesInFrame", front, sdk_front)):
        schema = Schema(type(theirs).get_schema().data)
        a, b = schema.decode(name, mine), schema.decode(name, theirs.encode())
        for m in (a, b):  # a zero timestamp field is left out by the SDK
            for stamped in [m, *m.get("transforms", [])]:
                stamped.setdefault("timestamp", {})
                stamped["timestamp"] = {"seconds": stamped["timestamp"].get("seconds", 0),
                                        "nanos": stamped["timestamp"].get("nanos", 0)}
        assert _filled(a) == _filled(b)


def test_a_message_that_breaks_its_schema_is_refused(recorded):
    schema = recorded["schemas"][recording.TF_TOPIC]
    decoder = Schema(schema.data)
    with pytest.raises(SchemaError):
        decoder.decode(schema.name, b"\x78\x01")  # field 15: not in foxglove.FrameTransforms
    with pytest.raises(SchemaError):
        decoder.decode(schema.name, b"\x09" + bytes(8))  # field 1 as a double: it is a message


def test_per_tick_channels_hold_every_tick_and_visual_ones_20_hz(recorded):
    msgs = recorded["messages"]
    for topic in (recording.STATE_TOPIC, recording.POSES_TOPIC, recording.TIMING_TOPIC):
        assert [m["tick"] for _, m in msgs[topic]] == list(range(TICKS)), topic
    for topic in (recording.TF_TOPIC, recording.SCENE_TOPIC, recording.FRONT_TOPIC, recording.METRICS_TOPIC):
        assert len(msgs[topic]) == math.ceil(TICKS / 5), topic  # every 5th tick of 100 Hz
    assert len(msgs[recording.STATUS_TOPIC]) >= math.ceil(TICKS / 10)
    assert len(msgs[recording.REFERENCE_TOPIC]) == math.ceil(TICKS / 100)


def test_fleetctl_channels_validate_against_their_schemas(recorded):
    state = jsonschema.Draft202012Validator(FLEET_STATE_SCHEMA)  # the documented shape, decoded from protobuf
    for _, message in recorded["messages"][recording.STATE_TOPIC][::101]:
        state.validate(message)
    for topic, (_, schema) in JSON_CHANNELS.items():
        validator = jsonschema.Draft202012Validator(schema)
        items = recorded["messages"][topic]
        for _, message in items[::37] + items[-3:]:
            validator.validate(message)


def _bits(node):
    """A decoded message with every float as its bit pattern (NaN equals NaN)."""
    if isinstance(node, dict):
        return {k: _bits(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_bits(v) for v in node]
    return struct.pack("<d", node) if type(node) is float else node


def test_the_state_message_holds_what_fleet_state_holds(short_run):
    """Decoded with a reader written from the protobuf encoding: the documented
    FleetState, every double the loop had (NaN and infinities as they were)."""
    info, records = short_run
    state, schema = StateEncoder(info), Schema(protobuf.descriptor_set())

    def encode(rec):
        return state.many(batch_of([rec]))[0]

    for rec in records[::7]:
        assert _bits(schema.decode("fleetctl.FleetState", encode(rec))) == _bits(fleet_state(rec, info))
    odd = records[3]
    pose = odd.pose.copy()
    pose[1, 0], pose[2, 1] = math.nan, -math.inf
    odd = dataclasses.replace(odd, pose=pose, v=odd.v * 0 + 1e-300, w=odd.w * 0 - 5e-324)
    message = schema.decode("fleetctl.FleetState", encode(odd))
    assert math.isnan(message["robots"][1]["pose"]["x"]) and message["robots"][2]["pose"]["y"] == -math.inf
    assert _bits(message) == _bits(fleet_state(odd, info))
    jsonschema.Draft202012Validator(FLEET_STATE_SCHEMA).validate(fleet_state(records[-1], info))


def test_the_per_tick_encoders_round_trip_every_float_bit_for_bit(short_run):
    from fleetctl.sinks.messages import MetricsEncoder, PoseFrameEncoder, TimingEncoder

    info, records = short_run
    state, frame, timing, metrics = StateEncoder(info), PoseFrameEncoder(), TimingEncoder(), MetricsEncoder(info)
    schema = Schema(protobuf.descriptor_set())
    rng = np.random.default_rng(7)
    for rec in records[::11]:
        scale = 10.0 ** rng.uniform(-300, 300, size=rec.pose.shape)
        rec = dataclasses.replace(rec, pose=rng.standard_normal(rec.pose.shape) * scale, lateness_s=rng.random() * 1e-7,
                                  send_failed=("R2", "R7"))
        (state_msg,), (frame_msg,), (timing_msg,) = (e.many(batch_of([rec], 3)) for e in (state, frame, timing))
        msg = schema.decode("fleetctl.FleetState", state_msg)
        got = np.array([[r["pose"]["x"], r["pose"]["y"], r["pose"]["theta"]] for r in msg["robots"]])
        assert got.tobytes() == rec.pose.tobytes()
        assert schema.decode("fleetctl.LoopTiming", timing_msg) == {
            "tick": rec.tick, "t_ns": rec.t_ns, "now_ns": rec.now_ns, "lateness_s": rec.lateness_s,
            "compute_s": rec.compute_s, "dropped": 3, "send_failed": ["R2", "R7"]}
        decoded = schema.decode("fleetctl.PoseFrame", frame_msg)
        decoded["latency"] = {e["key"]: e["value"] for e in decoded.get("latency", [])}  # a map: its entries
        f = rec.frame
        assert decoded == {"tick": rec.tick, "capture_ns": f.capture_ns, "receive_ns": f.receive_ns,
                           "frame_number": f.frame_number, "latency": dict(f.latency),
                           "bodies": [{"name": k, "x": b.x, "y": b.y, "theta": b.theta, "valid": b.valid}
                                      for k, b in f.bodies.items()]}
        json.loads(metrics.many(batch_of([rec]))[0])


def test_the_library_reader_and_the_written_out_reader_agree(recorded):
    """``fleetctl replay`` decodes with the protobuf library; the test's reader, written
    from the encoding, reads the same messages."""
    schema = recorded["schemas"][recording.STATE_TOPIC]
    decode = reader(schema.name, schema.data)
    with recorded["path"].open("rb") as f:
        for _, channel, message in list(make_reader(f).iter_messages(topics=[recording.STATE_TOPIC]))[::97]:
            assert decode(message.data) == Schema(schema.data).decode(schema.name, message.data)


def test_transforms_and_front_points_place_each_robot(recorded):
    states = {m["tick"]: m for _, m in recorded["messages"][recording.STATE_TOPIC]}
    for log_time, tf in recorded["messages"][recording.TF_TOPIC][::20]:
        tick = round(log_time / 1e7)  # 100 Hz from clock 0
        for t, robot in zip(tf["transforms"], states[tick]["robots"]):
            assert t["parent_frame_id"] == "world" and t["child_frame_id"] == robot["id"]
            assert t["translation"].get("x", 0.0) == robot["pose"]["x"]  # doubles, exactly
            assert t["translation"].get("y", 0.0) == robot["pose"]["y"]
            q = t["rotation"]
            angle = 2 * math.atan2(q.get("z", 0.0), q.get("w", 0.0)) - robot["pose"]["theta"]
            assert math.remainder(angle, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    _, front = recorded["messages"][recording.FRONT_TOPIC][-1]
    last = recorded["messages"][recording.STATE_TOPIC][-1][1]
    assert [p["position"]["x"] for p in front["poses"]] == [r["front"]["x"] for r in last["robots"]]


def test_the_scene_draws_robots_the_hull_the_reference_and_the_arena(recorded, sim8_path):
    _, robots = recorded["messages"][recording.ROBOTS_TOPIC][0]
    assert [e["id"] for e in robots["entities"]] == [f"robot/R{k}" for k in range(1, 9)]
    assert all(e["frame_locked"] and e["frame_id"] == e["id"].split("/")[1] for e in robots["entities"])
    assert all(len(e["cylinders"]) == 1 and len(e["arrows"]) == 1 for e in robots["entities"])
    _, scene = recorded["messages"][recording.SCENE_TOPIC][-1]
    by_id = {e["id"]: e for e in scene["entities"]}
    hull = by_id["leaders_hull"]["lines"][0]
    assert hull["type"] == 1 and len(hull["points"]) == 4  # LINE_LOOP through the 4 leaders
    assert len(by_id["targets"]["spheres"]) == 8
    _, ref = recorded["messages"][recording.REFERENCE_TOPIC][0]
    by_id = {e["id"]: e for e in ref["entities"]}
    assert len(by_id["reference_path"]["lines"][0]["points"]) > 100
    if yaml.safe_load(sim8_path.read_text()).get("safety", {}).get("geofence"):
        assert len(by_id["arena"]["lines"][0]["points"]) >= 3


def test_metrics_hold_each_robots_error_and_nearest_neighbour(recorded):
    states = {m["tick"]: m for _, m in recorded["messages"][recording.STATE_TOPIC]}
    for _, m in recorded["messages"][recording.METRICS_TOPIC][::50]:
        robots = states[m["tick"]]["robots"]
        front = np.array([(r["front"]["x"], r["front"]["y"]) for r in robots])
        target = np.array([(r["target"]["x"], r["target"]["y"]) for r in robots])
        gaps = np.linalg.norm(front[:, None] - front[None], axis=2) + np.diag(np.full(len(robots), np.inf))
        assert [r["id"] for r in m["robots"]] == [r["id"] for r in robots]
        assert [r["error"] for r in m["robots"]] == pytest.approx(np.linalg.norm(front - target, axis=1), abs=1e-12)
        assert [r["nearest"] for r in m["robots"]] == pytest.approx(gaps.min(axis=1), abs=1e-12)
        assert m["min_distance"] == pytest.approx(gaps.min(), abs=1e-12)


# ---------------------------------------------------------------- events, metadata


def test_events_are_recorded_with_their_reason_and_as_foxglove_logs(recorded):
    events = [m for _, m in recorded["messages"][recording.EVENTS_TOPIC]]
    assert events[0]["kind"] == "start" and events[0]["data"] == {"by": "recorder"}
    assert events[-1]["kind"] == "stop" and events[-1]["reason"] == "duration" and events[-1]["tick"] == TICKS
    assert all(e["reason"] and 0 <= e["tick"] <= TICKS for e in events)
    run_events = recorded["result"].verdict.events  # what the loop raised, as the Metrics sink saw it
    assert [(e["kind"], e["robots"]) for e in events[1:]] == [(e["kind"], e["robots"]) for e in run_events]
    logs = [m for _, m in recorded["messages"][recording.LOG_TOPIC]]
    assert len(logs) == len(events)
    assert logs[-1]["message"] == "stop: duration" and logs[-1]["level"] == 2  # foxglove.Log INFO
    assert logs[-1]["name"] == "fleetctl"


def test_metadata_and_attachments_describe_the_run(recorded, sim8_path):
    meta, att = recorded["meta"], recorded["attachments"]
    run_meta = meta["fleetctl"]
    from fleetctl import __version__

    assert run_meta["version"] == __version__ and run_meta["foxglove_sdk"]
    assert run_meta["pose_source"] == "sim" and run_meta["robot_link"] == "sim" and run_meta["dry_run"] == "true"
    assert run_meta["host"] and run_meta["robots"] == ",".join(f"R{k}" for k in range(1, 9))
    assert att["fleet.yaml"] == sim8_path.read_bytes()
    resolved = Fleet.model_validate(json.loads(att["fleet.resolved.json"]))
    assert resolved == parse_fleet(sim8_path.read_text())[0]
    assert meta["recording"]["dropped"] == "0" and meta["recording"]["stop_reason"] == "duration"
    assert int(meta["recording"]["written"]) == recorded["summary"].statistics.message_count


def test_timing_holds_deadline_start_lateness_and_compute(recorded):
    for _, m in recorded["messages"][recording.TIMING_TOPIC][:50]:
        assert m["t_ns"] == m["tick"] * 10_000_000 and m["now_ns"] == m["t_ns"]  # a simulated clock
        assert m["lateness_s"] == 0.0 and m["compute_s"] > 0.0 and m["dropped"] == 0


def test_the_recording_replays_and_recomputes_bit_for_bit(recorded):
    rec = read_recording(recorded["path"])
    assert rec.complete and rec.ticks == list(range(TICKS))
    again = recompute(rec)
    assert again.identical and again.ticks == TICKS


# ---------------------------------------------------------------- the former format


def test_a_recording_of_the_former_format_replays_and_recomputes_bit_for_bit():
    """Made by the JSON-only writer (every channel JSON, hand-written Foxglove schemas)."""
    rec = read_recording(LEGACY)
    assert rec.complete and rec.ticks == list(range(151))
    assert rec.channels[recording.TF_TOPIC] == "foxglove.FrameTransforms"
    with LEGACY.open("rb") as f:
        assert {c.message_encoding for c in make_reader(f).get_summary().channels.values()} == {"json"}
    again = recompute(rec)
    assert again.identical and again.ticks == 151 and again.differing == 0
    from click.testing import CliRunner

    from fleetctl.cli import main

    out = CliRunner().invoke(main, ["replay", str(LEGACY), "--recompute"])
    assert "151 ticks, 1208 commands through the control law: identical" in out.output, out.output


# ---------------------------------------------------------------- raw inputs


def test_raw_frames_and_statuses_are_recorded_as_delivered(tmp_path, sim8_path):
    """With mocap noise and frame loss: every tick's frame exactly, and the link status."""
    data = yaml.safe_load(sim8_path.read_text())
    data["sim"].update(noise_m=0.001, noise_rad=0.002, latency_s=0.01, loss=0.1, seed=3)
    fleet = parse_fleet(yaml.safe_dump(data))[0]
    seen = []

    class Keep(Sink):
        def on_tick(self, rec):
            seen.append((rec.frame, rec.link_status, rec.source_status))

    path = tmp_path / "noisy.mcap"
    run_fleet(fleet, duration_s=2.0, sinks=[Keep(), Recorder(path)])
    rec = read_recording(path)
    assert len(rec.frames) == len(seen) == 201
    repeats = 0
    for k, (frame, links, source) in enumerate(seen):
        msg = rec.frames[k]
        assert (msg["capture_ns"], msg["receive_ns"], msg["frame_number"]) == (
            frame.capture_ns, frame.receive_ns, frame.frame_number)
        assert msg["latency"] == dict(frame.latency)
        assert {b["name"]: (b["x"], b["y"], b["theta"], b["valid"]) for b in msg["bodies"]} == {
            n: (b.x, b.y, b.theta, b.valid) for n, b in frame.bodies.items()}
        repeats += k > 0 and msg["frame_number"] == rec.frames[k - 1]["frame_number"]
    assert repeats > 5  # lost frames: the source handed the previous one again, and so says the log
    last = rec.status[-1]
    k = last["tick"]
    assert last["source"] == seen[k][2]
    assert [s["odometry"]["x"] for s in last["links"]] == [seen[k][1][r].odometry[0] for r in rec.ids]
    assert recompute(rec).identical  # noise and loss are in the frames: the law replays exactly


# ---------------------------------------------------------------- a full queue


@pytest.fixture(scope="module")
def short_run():
    kept = {}

    class Keep(Sink):
        def on_start(self, info):
            kept["info"] = info

        def on_tick(self, rec):
            kept.setdefault("records", []).append(rec)

    from conftest import CONFIG

    fleet = parse_fleet((CONFIG / "sim8.yaml").read_text())[0]
    run_fleet(fleet, (CONFIG / "sim8.yaml").read_text(), duration_s=0.6, sinks=[Keep()])
    return kept["info"], kept["records"]


def test_the_writer_process_reports_a_file_it_cannot_open_before_the_run_starts(tmp_path, short_run):
    info, _ = short_run
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    recorder = Recorder(blocker / "run.mcap")
    with pytest.raises(FleetError, match="fleetctl-recorder: .*not-a-folder"):
        recorder.on_start(info)


def test_a_full_queue_of_a_real_time_run_drops_and_counts_ticks_but_keeps_events(tmp_path, short_run):
    """The loop hands 60 ticks over at once to a queue of 4: the writer process gets those
    the queue held, the rest are counted as dropped, and the events all arrive."""
    info, records = short_run
    path = tmp_path / "drops.mcap"
    recorder = Recorder(path, queue_size=4)  # when_full="auto": a real-time run drops
    recorder.on_start(dataclasses.replace(info, realtime=True))
    for rec in records[:60]:
        recorder.on_tick(rec)
    recorder.on_event(Event(0.5, Hold.ESTOP, "operator", ("R3",), "error"))
    recorder.on_stop(Ending(End.DURATION))
    rec = read_recording(path)
    assert recorder.dropped > 0 and len(rec.ticks) + recorder.dropped == 60
    assert rec.metadata["recording"]["dropped"] == str(recorder.dropped)
    assert rec.metadata["fleetctl"]["realtime"] == "true"
    assert [e["kind"] for e in rec.events] == ["start", "estop"]  # the loop, not driven here, raises "stop"
    assert recorder.finished
    assert recorder.written == int(rec.metadata["recording"]["written"]) == sum(rec.counts.values())
    again = recompute(rec)  # what was kept replays exactly
    assert again.identical and again.ticks == len(rec.ticks)


def test_a_simulated_clock_waits_for_room_instead_of_dropping(tmp_path, short_run):
    info, records = short_run
    assert not info.realtime  # a dry run on the simulated clock says so
    recorder = Recorder(tmp_path / "wait.mcap", queue_size=4)
    recorder.on_start(info)
    for rec in records[:60]:
        recorder.on_tick(rec)  # waits for the writer rather than drop
    recorder.on_stop(Ending(End.DURATION))
    assert recorder.dropped == 0
    assert read_recording(tmp_path / "wait.mcap").ticks == list(range(60))


def test_a_writer_behind_a_real_time_loop_skips_the_view_but_keeps_every_tick(tmp_path, short_run):
    """Ticks that started more than BEHIND_S ago when the writer reaches them are written
    without the Foxglove view; the fleetctl channels keep every tick."""
    from fleetctl.sinks.writer import BEHIND_S

    info, records = short_run
    now = time.monotonic_ns()
    late, fresh = now - round(10 * BEHIND_S * 1e9), now + 60 * 10**9
    ticks = [dataclasses.replace(r, now_ns=late if r.tick < 30 else fresh) for r in records[:60]]
    path = tmp_path / "behind.mcap"
    recorder = Recorder(path)
    recorder.on_start(dataclasses.replace(info, realtime=True))
    for rec in ticks:
        recorder.on_tick(rec)
    recorder.on_stop(Ending(End.DURATION))
    rec = read_recording(path)
    assert recorder.dropped == 0 and rec.ticks == list(range(60))
    assert rec.counts[recording.TF_TOPIC] == len(range(30, 60, 5))  # the view of the fresh ticks only


def test_the_writer_process_imports_no_session_audit_agents_cli_or_adapter(tmp_path, short_run):
    """What crosses to the writer is plain values: it needs only the sinks and the layers below."""
    info, records = short_run
    recorder = Recorder(tmp_path / "imports.mcap", live=("127.0.0.1", 0))
    recorder.on_start(info)
    for rec in records:
        recorder.on_tick(rec)
    recorder.on_event(Event(0.5, Hold.ESTOP, "operator", ("R3",), "error"))
    recorder.on_stop(Ending(End.DURATION))
    modules = recorder.writer_modules
    assert {"fleetctl.sinks.writer", "fleetctl.sinks.channels", "fleetctl.config.models"} <= set(modules)
    above = ("fleetctl.session", "fleetctl.audit", "fleetctl.agents", "fleetctl.cli", "fleetctl_adapters")
    assert [m for m in modules if m.split(".")[0] == "fleetctl_adapters" or m.startswith(above)] == []
    assert read_recording(tmp_path / "imports.mcap").status  # statuses crossed, as plain values


# ---------------------------------------------------------------- the Foxglove layout


def _resolve(message: dict, fields: str):
    """A Foxglove message path's value (``.a.b``, ``.robots[:]{id=="R1"}.v``), or KeyError."""
    value = message
    for name, _, wanted in re.findall(r'\.(\w+)(\[:\]\{id=="([^"]+)"\})?', fields):
        value = value[name]
        if wanted:
            (value,) = [item for item in value if item["id"] == wanted]
    return value


def test_the_layout_shows_recorded_channels_and_plots_recorded_fields(recorded):
    layout = json.loads((ROOT / "config" / "foxglove-layout.json").read_text())
    panels = layout["configById"]
    assert {p.split("!")[0] for p in panels} >= {"3D", "Plot", "RosOut"}
    scene = next(c for p, c in panels.items() if p.startswith("3D!"))
    assert set(scene["topics"]) <= set(CHANNELS) and recording.ROBOTS_TOPIC in scene["topics"]
    assert panels["RosOut!events"]["topicToRender"] == recording.LOG_TOPIC
    paths = [p["value"] for c in panels.values() for p in c.get("paths", [])]
    assert len(paths) > 30
    for path in paths:
        topic, fields = path[: path.index(".")], path[path.index("."):]
        _, message = recorded["messages"][topic][-1]
        assert isinstance(_resolve(message, fields), float), path
    assert set(_leaves(layout["layout"])) == set(panels)  # every panel placed, none missing


def _leaves(node):
    if isinstance(node, str):
        yield node
    else:
        yield from _leaves(node["first"])
        yield from _leaves(node["second"])


def test_metrics_are_computed_off_the_loop_as_the_loop_computes_distances(short_run):
    from fleetctl.sinks.messages import MetricsEncoder

    info, records = short_run
    assert Recorder.needs_distances is False
    n, (rows, cols) = len(info.ids), np.triu_indices(len(info.ids), 1)
    for rec, text in zip(records, MetricsEncoder(info).many(batch_of(records))):
        message = json.loads(text)
        square = np.full((n, n), np.inf)
        square[rows, cols] = square[cols, rows] = rec.distances  # as the loop computed them
        assert message["min_distance"] == pytest.approx(rec.distances.min(), abs=1e-12)
        assert [r["nearest"] for r in message["robots"]] == pytest.approx(square.min(axis=1), abs=1e-12)
        k = int(np.argmin(rec.distances))
        assert message["min_pair"] == f"{info.ids[rows[k]]}–{info.ids[cols[k]]}"


def test_a_batch_encodes_each_tick_as_the_tick_alone(short_run):
    """The writer process encodes runs of ticks at once: the same bytes as one by one."""
    from fleetctl.sinks.messages import MetricsEncoder, PoseFrameEncoder, TimingEncoder

    info, records = short_run
    for make in (lambda: StateEncoder(info), PoseFrameEncoder, TimingEncoder, lambda: MetricsEncoder(info)):
        together, alone = make().many(batch_of(records[:40])), make()
        assert together == [alone.many(batch_of([rec]))[0] for rec in records[:40]]
    picked = batch_of(records[:40]).select([3, 17])
    assert picked.ints[:, 0].tolist() == [records[3].tick, records[17].tick]
    assert np.array_equal(picked.column("pose"), np.stack([records[3].pose, records[17].pose]))


def test_foxglove_messages_of_mixed_timestamp_lengths_encode_together_as_alone(short_run):
    from fleetctl.sinks.foxglove import ViewEncoder

    info, records = short_run
    recs = records[:5]
    stamps = [0, 999, 10**9 + 5, 123_456_789_012_345, 999]  # varints of several lengths, one repeated
    pose, front = np.stack([r.pose for r in recs]), np.stack([r.front for r in recs])
    target, ref = np.stack([r.target for r in recs]), np.stack([r.ref_p for r in recs])
    front[2, :4] = [[0.1 * k, 0.2 * k] for k in range(4)]  # leaders on a line: another hull shape
    encode = {
        "tf": lambda layouts, rows: layouts.frame_transforms([stamps[i] for i in rows], pose[rows]),
        "front": lambda layouts, rows: layouts.poses_in_frame([stamps[i] for i in rows], front[rows], pose[rows, :, 2]),
    }
    for name, how in encode.items():
        together = how(ViewEncoder(info.ids, info.roles), list(range(5)))
        assert together == [how(ViewEncoder(info.ids, info.roles), [i])[0] for i in range(5)], name
    scenes = ViewEncoder(info.ids, info.roles)
    together = scenes.scene_updates(stamps, front, target, ref)
    assert together == [ViewEncoder(info.ids, info.roles).scene_updates([stamps[i]], front[i:i + 1], target[i:i + 1],
                                                               ref[i:i + 1])[0] for i in range(5)]
    assert len(set(together)) == 5


@pytest.mark.parametrize("t_ns", [0, 999, 10**9, 123_456_789_012_345])
def test_the_scene_encoded_from_templates_is_what_the_sdk_encodes(short_run, t_ns):
    """The hull, the targets and m(t), against the SDK's own message: every timestamp
    length, a polygon hull, and leaders on a line (drawn as a strip through them)."""
    from foxglove.messages import (
        Color,
        LinePrimitive,
        LinePrimitiveLineType,
        Point3,
        Pose,
        Quaternion,
        SceneEntity,
        SceneUpdate,
        SpherePrimitive,
        Timestamp,
        Vector3,
    )

    from fleetctl.sinks.foxglove import ROLE_COLORS, ViewEncoder, leaders_outline

    info, records = short_run
    rec = records[-1]
    leaders = [k for k, r in enumerate(info.roles) if r != "follower"]
    on_a_line = rec.front.copy()
    on_a_line[leaders] = [[0.1 * k, 0.2 * k] for k in range(len(leaders))]
    stamp = Timestamp(*divmod(t_ns, 10**9))

    def at(x, y):
        return Pose(position=Vector3(x=x, y=y, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))

    def sdk_scene(front):
        hull, loop = leaders_outline(front[leaders])
        kind = LinePrimitiveLineType.LineLoop if loop else LinePrimitiveLineType.LineStrip
        line = LinePrimitive(type=kind, pose=at(0.0, 0.0), thickness=0.02, color=Color(r=0.95, g=0.55, b=0.1, a=1.0),
                             points=[Point3(x=x, y=y, z=0.0) for x, y in hull])
        spheres = [SpherePrimitive(pose=at(x, y), size=Vector3(x=0.05, y=0.05, z=0.05),
                                   color=Color(r=ROLE_COLORS[r][0], g=ROLE_COLORS[r][1], b=ROLE_COLORS[r][2], a=0.8))
                   for (x, y), r in zip(rec.target, info.roles)]
        ref = SpherePrimitive(pose=at(*rec.ref_p[:2]), size=Vector3(x=0.08, y=0.08, z=0.08),
                              color=Color(r=0.1, g=0.8, b=0.2, a=1.0))
        return SceneUpdate(entities=[SceneEntity(timestamp=stamp, frame_id="world", id=i, **kw) for i, kw in (
            ("leaders_hull", {"lines": [line]}), ("targets", {"spheres": spheres}), ("reference", {"spheres": [ref]}))])

    schema, ours = SceneUpdate.get_schema(), ViewEncoder(info.ids, info.roles)
    strict, decode = Schema(schema.data), reader(schema.name, schema.data)  # decode: every field, defaults too
    for front, kind in ((rec.front, 1), (on_a_line, 0)):
        (mine,) = ours.scene_updates([t_ns], front[None], rec.target[None], rec.ref_p[None])
        strict.decode(schema.name, mine)
        assert decode(mine) == decode(sdk_scene(front).encode())
        assert decode(mine)["entities"][0]["lines"][0]["type"] == kind


# ---------------------------------------------------------------- the hand-over to the writer process


def test_a_tick_crosses_to_the_writer_process_as_the_loop_had_it(short_run):
    info, records = short_run
    for rec in records[::13]:
        batch = batch_of([rec], dropped=2, status=True)
        for name in ("pose", "pose_valid", "pose_age_s", "front", "target", "nominal", "repulsive", "u", "v", "w",
                     "saturated", "stopped", "ref_p", "ref_v"):
            assert np.array_equal(batch.column(name)[0], np.asarray(getattr(rec, name)), equal_nan=True), name
        assert batch.ints[0].tolist() == [rec.tick, rec.t_ns, rec.now_ns, 2]
        assert batch.column("t")[0] == rec.t and batch.send_failed[0] == rec.send_failed
        assert (batch.column("lateness_s")[0], batch.column("compute_s")[0]) == (rec.lateness_s, rec.compute_s)
        frame = rec.frame
        assert batch.heads[0] == (frame.capture_ns, frame.receive_ns, frame.frame_number, dict(frame.latency),
                                  tuple(frame.bodies))
        assert batch.column("bodies")[0].tolist() == [[b.x, b.y, b.theta] for b in frame.bodies.values()]
        links, source = batch.statuses[0]
        assert source == rec.source_status
        assert list(links) == [
            (rid, (s.connected, s.lost, s.link_age_s, s.odometry, s.wheel_velocities, s.battery_v, s.stalled,
                   s.motors_enabled, s.detail)) for rid, s in rec.link_status.items()]
    assert batch_of(records[:1]).statuses == (None,)  # not due: no status crosses


def test_the_pose_sources_status_is_read_only_on_the_ticks_that_record_it(tmp_path, sim8_path):
    """The loop hands the source's status on demand: read on the recorder's status ticks
    (10 Hz of a 100 Hz run), not every tick, and recorded as it was at its tick."""
    fleet = parse_fleet(sim8_path.read_text())[0]
    reads = []

    def count_reads(loop):
        status = loop.source.status
        loop.source.status = lambda: reads.append(loop.ticks) or {**status(), "read_at": loop.ticks}

    path = tmp_path / "status.mcap"
    run_fleet(fleet, duration_s=2.0, sinks=[Recorder(path)], on_loop=count_reads)
    rec = read_recording(path)
    assert len(rec.frames) == 201 and 20 <= len(rec.status) <= 25
    assert reads[:len(rec.status)] == [s["tick"] for s in rec.status]
    assert [s["source"]["read_at"] for s in rec.status] == [s["tick"] for s in rec.status]

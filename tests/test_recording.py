"""The MCAP recorder: every channel, Foxglove's schemas, raw inputs, metadata, and a full
queue that drops (and counts) instead of blocking the loop."""

from __future__ import annotations

import dataclasses
import json
import math
import threading

import jsonschema
import pytest
import yaml
from mcap.reader import make_reader

from fleetctl.sinks import foxglove
from fleetctl.sinks import recorder as recording
from fleetctl.config import Fleet, parse_fleet
from fleetctl.reasons import End, Ending, Hold
from fleetctl.sinks.base import Event, Sink
from fleetctl.sinks.recorder import CHANNELS, Recorder
from fleetctl.audit.recompute import recompute
from fleetctl.audit.recording import read_recording
from fleetctl.session.run import run, run_fleet

TICKS = 1201  # 12 s at 100 Hz, ticks 0..1200


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from conftest import CONFIG

    path = tmp_path_factory.mktemp("rec") / "sim8.mcap"
    result = run(CONFIG / "sim8.yaml", dry_run=True, duration_s=12.0, record=path)
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages: dict[str, list] = {}
        for schema, channel, message in reader.iter_messages():
            messages.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    return dict(path=path, result=result, summary=summary, messages=messages, meta=meta, attachments=attachments)


# ---------------------------------------------------------------- channels


def test_the_reader_lists_every_channel_with_its_schema(recorded):
    summary = recorded["summary"]
    schemas = summary.schemas
    listed = {c.topic: c for c in summary.channels.values()}
    assert set(listed) == set(CHANNELS)
    for topic, (name, schema) in CHANNELS.items():
        channel = listed[topic]
        assert channel.message_encoding == "json"
        assert schemas[channel.schema_id].encoding == "jsonschema"
        assert schemas[channel.schema_id].name == name
        assert json.loads(schemas[channel.schema_id].data) == schema
        assert summary.statistics.channel_message_counts[channel.id] > 0, topic


def test_per_tick_channels_hold_every_tick_and_visual_ones_20_hz(recorded):
    msgs = recorded["messages"]
    for topic in (recording.STATE_TOPIC, recording.POSES_TOPIC, recording.TIMING_TOPIC):
        assert [m["tick"] for _, m in msgs[topic]] == list(range(TICKS)), topic
    for topic in (recording.TF_TOPIC, recording.SCENE_TOPIC, recording.FRONT_TOPIC):
        assert len(msgs[topic]) == math.ceil(TICKS / 5), topic  # every 5th tick of 100 Hz
    assert len(msgs[recording.STATUS_TOPIC]) >= math.ceil(TICKS / 10)
    assert len(msgs[recording.REFERENCE_TOPIC]) == math.ceil(TICKS / 100)


def test_fleetctl_channels_validate_against_their_schemas(recorded):
    for topic in (recording.STATE_TOPIC, recording.POSES_TOPIC, recording.TIMING_TOPIC,
                  recording.STATUS_TOPIC, recording.EVENTS_TOPIC):
        validator = jsonschema.Draft202012Validator(CHANNELS[topic][1])
        for _, message in recorded["messages"][topic][:200]:
            validator.validate(message)


# ---------------------------------------------------------------- Foxglove

#: Field names of Foxglove's message schemas, from its documentation (docs.foxglove.dev,
#: "Message schemas"), written here independently of fleetctl.sinks.foxglove.
FOXGLOVE_FIELDS = {
    "foxglove.FrameTransform": {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"},
    "foxglove.SceneUpdate": {"deletions", "entities"},
    "foxglove.SceneEntity": {"timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows",
                             "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"},
    "foxglove.LinePrimitive": {"type", "pose", "thickness", "scale_invariant", "points", "color", "colors", "indices"},
    "foxglove.CylinderPrimitive": {"pose", "size", "bottom_scale", "top_scale", "color"},
    "foxglove.ArrowPrimitive": {"pose", "shaft_length", "shaft_diameter", "head_length", "head_diameter", "color"},
    "foxglove.PosesInFrame": {"timestamp", "frame_id", "poses"},
    "foxglove.Log": {"timestamp", "level", "message", "name", "file", "line"},
}


def test_our_foxglove_schemas_have_foxglove_field_names():
    s = foxglove.SCHEMAS
    entity = s["foxglove.SceneUpdate"]["properties"]["entities"]["items"]
    found = {
        "foxglove.FrameTransform": s["foxglove.FrameTransforms"]["properties"]["transforms"]["items"],
        "foxglove.SceneUpdate": s["foxglove.SceneUpdate"],
        "foxglove.SceneEntity": entity,
        "foxglove.LinePrimitive": entity["properties"]["lines"]["items"],
        "foxglove.CylinderPrimitive": entity["properties"]["cylinders"]["items"],
        "foxglove.ArrowPrimitive": entity["properties"]["arrows"]["items"],
        "foxglove.PosesInFrame": s["foxglove.PosesInFrame"],
        "foxglove.Log": s["foxglove.Log"],
    }
    for name, schema in found.items():
        assert set(schema["properties"]) == FOXGLOVE_FIELDS[name], name
        assert schema.get("title") == name
    time = s["foxglove.Log"]["properties"]["timestamp"]
    assert set(time["properties"]) == {"sec", "nsec"} and time["properties"]["nsec"]["maximum"] == 999_999_999
    assert [c["const"] for c in s["foxglove.Log"]["properties"]["level"]["oneOf"]] == [0, 1, 2, 3, 4, 5]


@pytest.mark.parametrize("topic", [recording.TF_TOPIC, recording.SCENE_TOPIC, recording.ROBOTS_TOPIC,
                                   recording.REFERENCE_TOPIC, recording.FRONT_TOPIC, recording.LOG_TOPIC])
def test_foxglove_channels_validate_against_foxglove_schemas(recorded, topic):
    validator = jsonschema.Draft202012Validator(foxglove.SCHEMAS[CHANNELS[topic][0]])
    for log_time, message in recorded["messages"][topic]:
        validator.validate(message)
        stamp = message.get("timestamp") or _first_stamp(message)
        if stamp is not None and topic not in (recording.ROBOTS_TOPIC, recording.REFERENCE_TOPIC):
            assert stamp["sec"] * 10**9 + stamp["nsec"] == log_time  # stamped with the tick's time


def _first_stamp(message: dict):
    if message.get("transforms"):
        return message["transforms"][0]["timestamp"]
    if message.get("entities"):
        return message["entities"][0]["timestamp"]
    return None


def test_the_schemas_reject_what_foxglove_would_not_read():
    tf = jsonschema.Draft202012Validator(foxglove.SCHEMAS["foxglove.FrameTransforms"])
    good = foxglove.frame_transforms(5, ["R1"], __import__("numpy").array([[1.0, 2.0, 0.5]]))
    tf.validate(good)
    bad = json.loads(json.dumps(good))
    bad["transforms"][0]["parent_frame"] = bad["transforms"][0].pop("parent_frame_id")
    with pytest.raises(jsonschema.ValidationError):
        tf.validate(bad)
    logv = jsonschema.Draft202012Validator(foxglove.SCHEMAS["foxglove.Log"])
    with pytest.raises(jsonschema.ValidationError):
        logv.validate(foxglove.log(0, "info", "x") | {"level": 7})
    scene = jsonschema.Draft202012Validator(foxglove.SCHEMAS["foxglove.SceneUpdate"])
    entity = foxglove.entity(0, "e")
    del entity["models"]
    with pytest.raises(jsonschema.ValidationError):
        scene.validate({"deletions": [], "entities": [entity]})


def test_transforms_and_front_points_place_each_robot(recorded):
    states = {m["tick"]: m for _, m in recorded["messages"][recording.STATE_TOPIC]}
    for log_time, tf in recorded["messages"][recording.TF_TOPIC][::20]:
        tick = round(log_time / 1e7)  # 100 Hz from clock 0
        for t, robot in zip(tf["transforms"], states[tick]["robots"]):
            assert t["parent_frame_id"] == "world" and t["child_frame_id"] == robot["id"]
            assert t["translation"]["x"] == pytest.approx(robot["pose"]["x"], abs=1e-4)
            assert t["translation"]["y"] == pytest.approx(robot["pose"]["y"], abs=1e-4)
            q = t["rotation"]
            angle = 2 * math.atan2(q["z"], q["w"]) - robot["pose"]["theta"]
            assert math.remainder(angle, 2 * math.pi) == pytest.approx(0.0, abs=1e-5)
    _, front = recorded["messages"][recording.FRONT_TOPIC][-1]
    last = recorded["messages"][recording.STATE_TOPIC][-1][1]
    assert [p["position"]["x"] for p in front["poses"]] == pytest.approx([r["front"]["x"] for r in last["robots"]], abs=1e-4)


def test_the_scene_draws_robots_the_hull_and_the_reference(recorded):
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
    assert len(ref["entities"][0]["lines"][0]["points"]) > 100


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
    assert logs[-1]["message"] == "stop: duration" and logs[-1]["level"] == 2


def test_metadata_and_attachments_describe_the_run(recorded, sim8_path):
    meta, att = recorded["meta"], recorded["attachments"]
    run_meta = meta["fleetctl"]
    from fleetctl import __version__

    assert run_meta["version"] == __version__
    assert run_meta["pose_source"] == "sim" and run_meta["robot_link"] == "sim" and run_meta["dry_run"] == "true"
    assert run_meta["host"] and run_meta["robots"] == ",".join(f"R{k}" for k in range(1, 9))
    assert att["fleet.yaml"] == sim8_path.read_bytes()
    resolved = Fleet.model_validate(json.loads(att["fleet.resolved.json"]))
    assert resolved == parse_fleet(sim8_path.read_text())[0]
    assert meta["recording"]["dropped"] == "0" and meta["recording"]["stop_reason"] == "duration"


def test_timing_holds_deadline_start_lateness_and_compute(recorded):
    for _, m in recorded["messages"][recording.TIMING_TOPIC][:50]:
        assert m["t_ns"] == m["tick"] * 10_000_000 and m["now_ns"] == m["t_ns"]  # a simulated clock
        assert m["lateness_s"] == 0.0 and m["compute_s"] > 0.0 and m["dropped"] == 0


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


@pytest.fixture
def blocked_writer(monkeypatch):
    """The writer thread stops at its first tick until ``release`` is set."""
    entered, release = threading.Event(), threading.Event()
    original = recording._Session.tick

    def tick(self, rec, **options):
        entered.set()
        release.wait(10.0)
        original(self, rec, **options)

    monkeypatch.setattr(recording._Session, "tick", tick)
    yield entered, release
    release.set()


def test_a_full_queue_drops_and_counts_ticks_but_keeps_events(tmp_path, short_run, blocked_writer):
    info, records = short_run
    entered, release = blocked_writer
    path = tmp_path / "drops.mcap"
    recorder = Recorder(path, queue_size=4, when_full="drop")
    recorder.on_start(info)
    recorder.on_tick(records[0])
    assert entered.wait(5.0)  # the writer holds tick 0; the queue is empty
    for rec in records[1:50]:
        recorder.on_tick(rec)  # returns at once: 4 fit, the rest are dropped
    recorder.on_event(Event(0.5, Hold.ESTOP, "operator", ("R3",), "error"))  # never dropped
    assert recorder.dropped == 45
    release.set()
    for rec in records[50:60]:
        _put_when_room(recorder, rec)
    recorder.on_stop(Ending(End.DURATION))
    rec = read_recording(path)
    assert rec.ticks == [0, 1, 2, 3, 4, *range(50, 60)]
    assert rec.metadata["recording"]["dropped"] == "45"
    assert [e["kind"] for e in rec.events] == ["start", "estop"]  # the loop, not driven here, raises "stop"
    again = recompute(rec)
    assert again.ticks == 5 and "tick 5" in again.incomplete and again.identical


def _put_when_room(recorder: Recorder, rec) -> None:
    """Hand over a record once the writer has room (bounded wait)."""
    import time

    deadline = time.monotonic() + 5.0
    while recorder._queue.full() and time.monotonic() < deadline:
        time.sleep(0.005)
    dropped = recorder.dropped
    recorder.on_tick(rec)
    assert recorder.dropped == dropped


def test_a_simulated_clock_running_ahead_waits_instead_of_dropping(tmp_path, short_run, blocked_writer):
    info, records = short_run
    entered, release = blocked_writer
    recorder = Recorder(tmp_path / "wait.mcap", queue_size=4)  # when_full="auto"
    recorder.on_start(info)
    recorder.on_tick(records[0])
    assert entered.wait(5.0)
    for rec in records[1:5]:
        recorder.on_tick(rec)  # the queue is now full
    timer = threading.Timer(0.2, release.set)
    timer.start()
    ahead = dataclasses.replace(records[5], now_ns=records[0].now_ns + 100 * 10**9)  # 100 s of clock at once
    recorder.on_tick(ahead)  # waits for the writer rather than drop
    timer.join(5.0)
    recorder.on_stop(Ending(End.DURATION))
    assert recorder.dropped == 0
    assert read_recording(tmp_path / "wait.mcap").ticks == [0, 1, 2, 3, 4, 5]


def test_a_writer_behind_a_real_time_loop_skips_the_view_but_keeps_every_tick(tmp_path, short_run, blocked_writer):
    info, records = short_run  # 0.6 s of clock: not ahead of the wall clock
    entered, release = blocked_writer
    path = tmp_path / "behind.mcap"
    recorder = Recorder(path, queue_size=100)
    recorder.on_start(info)
    recorder.on_tick(records[0])
    assert entered.wait(5.0)
    for rec in records[1:61]:
        recorder.on_tick(rec)  # 60 queued behind the writer
    release.set()
    recorder.on_stop(Ending(End.DURATION))
    assert recorder.dropped == 0
    rec = read_recording(path)
    assert rec.ticks == list(range(61))
    # tick k is written with 60 − k records behind it: the view is skipped while that is large
    shown = [k for k in range(0, 61, 5) if k == 0 or 60 - k < recording._SHED_BACKLOG]
    assert rec.counts[recording.TF_TOPIC] == len(shown) < 13

"""control-law.md §7: a dry run of the article's scenarios reproduces the claims and figures."""

import math

import jsonschema
import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from protobuf_schema import Schema

from fleetctl.config import parse_fleet
from fleetctl.reasons import End
from fleetctl.session.run import run, run_fleet
from fleetctl.sinks.schemas import FLEET_STATE_SCHEMA, STATE_TOPIC
from fleetctl.sinks.verdict import ERROR_TOLERANCE

# The reference figures of control-law.md §7: final errors, max after 10 s, the latest
# "inside since", the minimum distance and when, and max ‖u‖ / |v| / |w|.
REFERENCE = {
    ("sim8", None): dict(track=2.53e-5, form=2.06e-5, cont=1.66e-5, track10=1.06e-4, form10=2.20e-4,
                         cont10=1.76e-4, since=1.79, dmin=0.2446, dmin_t=0.55, u=1.54, v=1.51, w=9.45),
    ("sim8", (0.5, 2.0)): dict(track=2.53e-5, form=2.06e-5, cont=1.66e-5, track10=5.01e-4, form10=2.20e-4,
                               cont10=1.76e-4, since=3.66, dmin=0.2436, dmin_t=None, u=0.58, v=0.50, w=2.00),
    ("lab4", None): dict(track=2.02e-5, form=1.92e-5, cont=6.46e-7, track10=7.97e-5, form10=1.78e-4,
                         cont10=2.50e-5, since=0.91, dmin=0.2617, dmin_t=0.45, u=1.06, v=1.01, w=5.44),
    ("lab4", (0.5, 2.0)): dict(track=2.02e-5, form=1.92e-5, cont=6.46e-7, track10=1.34e-4, form10=1.78e-4,
                               cont10=2.50e-5, since=1.60, dmin=0.2657, dmin_t=None, u=0.58, v=0.50, w=2.00),
}


@pytest.fixture(scope="module", params=list(REFERENCE), ids=lambda k: f"{k[0]}-{'limits' if k[1] else 'free'}")
def scenario(request):
    name, limits = request.param
    from conftest import CONFIG

    from fleetctl.config import load_fleet
    from fleetctl.session.run import with_limits

    # "free" is the article's unlimited run, whatever limits the fleet file sets for the lab
    fleet = with_limits(load_fleet(CONFIG / f"{name}.yaml"), *(limits or (None, None)))
    result = run_fleet(fleet, dry_run=True, duration_s=72.0)
    return request.param, result


def test_claims_hold(scenario):
    (name, limits), result = scenario
    v = result.verdict
    assert result.ending.end is End.DURATION and result.ticks == 7201
    # the simulation holds the article's 1 mm, whatever tolerance the fleet file sets
    assert v.tracking_max_after < ERROR_TOLERANCE and v.tracking_final < ERROR_TOLERANCE
    assert max(v.formation_max_after.values()) < ERROR_TOLERANCE
    assert max(v.formation_final.values()) < ERROR_TOLERANCE
    assert all(v.followers_inside_at_end.values())
    assert all(s is not None and s < 10.0 for s in v.followers_inside_since.values())
    assert v.min_distance >= 0.2
    assert v.ok, [c for c in v.claims if not c.holds]
    if limits:
        assert v.max_v <= 0.5 + 1e-9 and v.max_w <= 2.0 + 1e-9


def test_figures_are_close_to_the_reference(scenario):
    key, result = scenario
    ref, v = REFERENCE[key], result.verdict

    def close(value, expected, rel=0.1, abs_=0.0):
        return math.isclose(value, expected, rel_tol=rel, abs_tol=abs_)

    assert close(v.tracking_final, ref["track"], 0.2)
    assert close(max(v.formation_final.values()), ref["form"], 0.2)
    assert close(v.containment_final, ref["cont"], 0.2)
    assert close(v.tracking_max_after, ref["track10"], 0.2)
    assert close(max(v.formation_max_after.values()), ref["form10"], 0.2)
    assert close(v.containment_max_after, ref["cont10"], 0.2)
    assert close(max(v.followers_inside_since.values()), ref["since"], abs_=0.1)
    assert close(v.min_distance, ref["dmin"], abs_=2e-3)
    if ref["dmin_t"] is not None:
        assert close(v.min_distance_t, ref["dmin_t"], abs_=0.05)
    assert close(v.max_u, ref["u"], abs_=0.02)
    assert close(v.max_v, ref["v"], abs_=0.02)
    assert close(v.max_w, ref["w"], abs_=0.05)


@pytest.mark.parametrize(
    "option, value, cont_final, dmin",
    [("followers", "exact", 1.80e-7, 0.2446), ("feedforward", "measured", 1.66e-5, 0.2288)],
)
def test_variants_of_the_reference(sim8_path, option, value, cont_final, dmin):
    """control-law.md §7: exact followers solve the coupled equations (final containment
    error ~1.8e-7 m); measured feed-forward copies the main leader's avoidance (0.2288 m)."""
    data = yaml.safe_load(sim8_path.read_text())
    data[option] = value
    v = run_fleet(parse_fleet(yaml.safe_dump(data))[0], duration_s=72.0).verdict
    assert math.isclose(v.containment_final, cont_final, rel_tol=0.2)
    assert math.isclose(v.min_distance, dmin, abs_tol=2e-3)
    assert v.ok


def test_imperfect_mocap_keeps_distance_and_bounds_errors(sim8_path):
    """1 mm noise, 10 ms latency and 5 % frame loss on sim8."""
    data = yaml.safe_load(sim8_path.read_text())
    data["sim"].update(noise_m=0.001, latency_s=0.010, loss=0.05, seed=11)
    fleet = parse_fleet(yaml.safe_dump(data))[0]
    v = run_fleet(fleet, duration_s=72.0).verdict
    assert v.min_distance >= 0.2
    # measured (seed 11): 5.4 mm tracking, 8.0 mm formation, 4.9 mm containment after 10 s
    # (noise plus the latency's lag along the path); we assert 15 mm
    assert v.tracking_max_after < 0.015
    assert max(v.formation_max_after.values()) < 0.015
    assert v.containment_max_after < 0.015
    assert all(v.followers_inside_at_end.values())


def test_recording_holds_one_valid_state_message_per_tick(sim8_path, tmp_path):
    path = tmp_path / "run.mcap"
    result = run(sim8_path, dry_run=True, duration_s=3.0, record=path)
    assert result.record_path == path and result.ticks == 301
    validator = jsonschema.Draft202012Validator(FLEET_STATE_SCHEMA)
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {s.id: s for s in summary.schemas.values()}
        channel = next(c for c in summary.channels.values() if c.topic == STATE_TOPIC)
        schema = schemas[channel.schema_id]
        assert channel.message_encoding == "protobuf"
        assert (schema.name, schema.encoding) == ("fleetctl.FleetState", "protobuf")
        decoder = Schema(schema.data)  # the file's own schema, no generated code
        ticks = []
        for _, ch, message in reader.iter_messages(topics=[STATE_TOPIC]):
            state = decoder.decode(schema.name, message.data)
            validator.validate(state)
            assert message.log_time == round(state["t"] * 1e9)
            ticks.append(state["tick"])
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    assert ticks == list(range(301))
    assert attachments["fleet.yaml"] == sim8_path.read_bytes()
    assert [r["id"] for r in state["robots"]] == [f"R{k}" for k in range(1, 9)]
    roles = {r["id"]: r["role"] for r in state["robots"]}
    assert roles["R8"] == "main_leader" and roles["R5"] == "leader" and roles["R1"] == "follower"


def test_limits_are_applied_once_and_each_robot_gets_the_recorded_command(lab4_path):
    """The mapping limits (v, w) keeping u's direction; the gate and the link change nothing,
    so what is recorded is what the robot got, and it is within the limits."""
    from fleetctl_adapters.sim import _WORLD_KEY

    from fleetctl.session.run import with_limits
    from fleetctl.sinks.base import Sink

    fleet = with_limits(parse_fleet(lab4_path.read_text())[0], 0.4, 0.8)
    shared: dict = {}
    seen = {"ticks": 0, "saturated": 0}

    class Compare(Sink):
        def on_tick(self, rec):
            got = shared[_WORLD_KEY].cmd  # what each simulated robot was last commanded
            assert np.array_equal(got[:, 0], rec.v) and np.array_equal(got[:, 1], rec.w), rec.tick
            assert np.all(np.abs(rec.v) <= 0.4) and np.all(np.abs(rec.w) <= 0.8), rec.tick
            seen["ticks"] += 1
            seen["saturated"] += int(rec.saturated.any())

    run_fleet(fleet, duration_s=5.0, shared=shared, sinks=[Compare()])
    assert seen["ticks"] == 501 and seen["saturated"] > 10  # the limits were exercised


def test_a_fleet_files_claims_set_the_verdicts_tolerances(sim8_path):
    """The same run judged by the article's 1 mm (sim8's claims) fails at 5 s; with the
    fleet file's own tracking tolerance it holds, and the failure names the key."""
    data = yaml.safe_load(sim8_path.read_text())
    strict = run_fleet(parse_fleet(yaml.safe_dump(data))[0], duration_s=5.0).verdict
    data["claims"] = {"transient_s": 4.0, "tracking_m": 0.05, "formation_m": 0.05}
    loose = run_fleet(parse_fleet(yaml.safe_dump(data))[0], duration_s=5.0).verdict
    failed = {c.name: c for c in strict.claims if not c.holds}
    assert "tracking" in failed and "claims.tracking_m" in failed["tracking"].detail
    assert loose.ok and strict.tracking_final == loose.tracking_final
    assert "< 0.05 m" in next(c for c in loose.claims if c.name == "tracking").detail

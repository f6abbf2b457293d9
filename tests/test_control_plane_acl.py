"""A locked-down control plane: a Zenoh router on loopback with user/password
authentication and access control (the lab configuration of docs/distributed.md). Only the
operator may put ``cmd/**``; a session without credentials is refused by Zenoh itself."""

import json
import subprocess
import sys
import threading
import time

import pytest
import yaml
import zenoh
from conftest import CEILING_S

from fleetctl.agents.net import free_loopback_port
from fleetctl.agents.wire import decode_row

USERS = {"operator": "op-secret", "agent": "agent-secret", "viewer": "view-secret"}


def router_config(endpoint: str, users_file: str) -> dict:
    """The lab's router: every session authenticates; only ``operator`` may put commands."""
    return {
        "mode": "router",
        "listen": {"endpoints": [endpoint]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": "router", "password": "router-secret", "dictionary_file": users_file}}},
        "access_control": {
            "enabled": True,
            "default_permission": "allow",
            "rules": [{"id": "no_commands", "messages": ["put", "delete"], "flows": ["ingress"], "permission": "deny",
                       "key_exprs": ["fleetctl/*/cmd/**"]}],
            "subjects": [{"id": "not_operators", "usernames": ["agent", "viewer"]}],
            "policies": [{"rules": ["no_commands"], "subjects": ["not_operators"]}],
        },
    }


def client_config(endpoint: str, user: str | None) -> dict:
    conf = {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}}}
    if user:
        conf["transport"] = {"auth": {"usrpwd": {"user": user, "password": USERS[user]}}}
    return conf


def _open(conf: dict):
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


def test_only_the_authorised_operator_stops_the_agents(lab4_path, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    agent_conf = tmp_path / "agent.json5"
    agent_conf.write_text(json.dumps(client_config(endpoint, "agent")))
    data = yaml.safe_load(lab4_path.read_text())
    data["telemetry"] = {"zenoh_config": str(agent_conf)}
    fleet_file = tmp_path / "lab4.yaml"
    fleet_file.write_text(yaml.safe_dump(data))
    ids = [r["id"] for r in data["robots"]]
    prefix = f"fleetctl/{data['name']}"

    router = _open(router_config(endpoint, str(users)))
    operator = _open(client_config(endpoint, "operator"))
    procs = []
    alive, ticks, stops = set(), {}, {}
    changed = threading.Condition()

    def on_token(sample):
        with changed:
            (alive.add if sample.kind == zenoh.SampleKind.PUT else alive.discard)(str(sample.key_expr))
            changed.notify_all()

    def on_tick(sample):
        row = decode_row(sample.payload.to_bytes(), ids)
        with changed:
            ticks[row["id"]] = row["tick"]
            changed.notify_all()

    def on_event(sample):
        e = json.loads(sample.payload.to_bytes())
        if e["kind"] == "stop" and e.get("data", {}).get("by", "").startswith("agent/"):
            with changed:
                stops.setdefault(e["robots"][0], e["reason"])
                changed.notify_all()

    subs = [operator.liveliness().declare_subscriber(f"{prefix}/alive/**", on_token, history=True),
            operator.declare_subscriber(f"{prefix}/agent/*", on_tick),
            operator.declare_subscriber(f"{prefix}/events", on_event)]

    def wait_for(predicate, timeout_s=CEILING_S):
        with changed:
            return changed.wait_for(predicate, timeout_s)

    try:
        common = ["--fleet", str(fleet_file), "--connect", endpoint]
        procs.append(subprocess.Popen([sys.executable, "-m", "fleetctl", "world", *common]))
        for rid in ids:
            procs.append(subprocess.Popen([sys.executable, "-m", "fleetctl", "agent", *common, "--robot", rid,
                                           "--dry-run", "--duration", "120"]))
        wanted = {f"{prefix}/alive/agent/{rid}" for rid in ids} | {f"{prefix}/alive/world/{data['name']}"}
        assert wait_for(lambda: wanted <= alive), f"not up: {wanted - alive}"
        operator.put(f"{prefix}/start", json.dumps({"t0_ns": time.time_ns() + 300_000_000}))
        assert wait_for(lambda: len(ticks) == len(ids) and min(ticks.values()) >= 50)

        with pytest.raises(zenoh.ZError):  # no credentials: Zenoh refuses the session
            _open(client_config(endpoint, None))
        viewer = _open(client_config(endpoint, "viewer"))
        try:
            viewer.put(f"{prefix}/cmd/stop", "viewer")  # authenticated, but denied by the ACL
            assert not wait_for(lambda: bool(stops), 0.5)
        finally:
            viewer.close()
        with changed:
            before = dict(ticks)
        assert wait_for(lambda: all(ticks[r] > before[r] + 20 for r in ids)), "the agents kept running"

        operator.put(f"{prefix}/cmd/stop", "operator")
        assert wait_for(lambda: len(stops) == len(ids)), stops
        assert all("zenoh cmd/stop: operator" in reason for reason in stops.values())
        for p in procs[1:]:
            assert p.wait(timeout=CEILING_S) == 130
    finally:
        for sub in subs:
            sub.undeclare()
        for p in procs:
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        operator.close()
        router.close()

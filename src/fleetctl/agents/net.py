"""Zenoh sessions of a distributed run: the fleet's telemetry settings, or a loopback hub."""

from __future__ import annotations

import json
import socket
from collections.abc import Sequence

import zenoh

from fleetctl.config import Telemetry
from fleetctl.sinks.telemetry import session_config


def config_for(cfg: Telemetry, connect: Sequence[str] = (), mode: str | None = None) -> zenoh.Config:
    """The fleet's session config; ``connect`` (if given) replaces its endpoints, and the
    process is then a Zenoh client of the router there (a child of ``run --agents``, a
    watch, an operator): a router forwards between its clients, while peers without
    gossip scouting would each need a direct link to one another."""
    if connect:
        cfg = cfg.model_copy(update={"connect": list(connect), "listen": []})
        mode = mode or "client"
    conf = session_config(cfg)
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    return conf


def open_session(cfg: Telemetry, connect: Sequence[str] = (), mode: str | None = None):
    return zenoh.open(config_for(cfg, connect, mode))


def publisher(session, key: str, lossless: bool):
    """A publisher on ``key``. Lossless: a put waits for room rather than be dropped when a
    receiver is behind (what the record and a lock-step run are made of); otherwise the
    newest message matters and an old one may be dropped."""
    if lossless:
        return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    return session.declare_publisher(key)


def free_loopback_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def hub_config(endpoint: str) -> zenoh.Config:
    """A router on one loopback endpoint, no scouting: the hub of a one-machine run."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/endpoints", "[]")
    return conf

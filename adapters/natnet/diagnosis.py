"""What a person reads when no tracked pose arrives from Motive: the likely cause, from
what did arrive (the NatNet source's status counters)."""

from __future__ import annotations

from typing import Any

from fleetctl_adapters.natnet.client import Endpoints
from fleetctl_adapters.natnet.settings import NatNetSettings


def diagnose(st: dict[str, Any], s: NatNetSettings, endpoints: Endpoints | None, *, started: bool,
             known_bodies: list[str]) -> str:
    """Why no tracked pose has arrived (or that poses do arrive), from the source's status
    ``st``: one paragraph for a person."""
    where = f"{s.server}:{s.command_port}"
    transport = st["transport"] or "not chosen"
    n, ok = st["datagrams_received"], st["datagrams_decoded"]
    frames = st["decoded"].get("frame", 0)
    if not started and n == 0:
        return f"The NatNet pose source for {where} was not started."
    server = st["server"]
    said = (f"Motive ({server['app']} {server['app_version']}, NatNet "
            f"{server['natnet_version']}) answered at {where}" if server else
            f"Motive did not answer the handshake at {where}")
    if n == 0:
        hint = ("check the Motive PC's address (pose_source.settings.server), that streaming "
                "is on in Motive (Broadcast Frame Data) with its Local Interface on the NIC "
                "facing this host (not loopback), and that UDP 1510-1511 passes its firewall")
        return f"No NatNet datagram arrived at all: {said}. {hint[0].upper()}{hint[1:]}."
    if frames == 0:
        return _no_frames(st, said, n, ok, transport, endpoints)
    if st["frames_delivered"] == 0:
        return (f"{frames} frames arrived but none was delivered: {st['reordered']} older than "
                f"frame {st['last_frame_number']} ({st['duplicates']} duplicates). The frame "
                "numbers went back without a newer send time; is another Motive streaming?")
    return _bodies_report(st, frames, known_bodies)


def _no_frames(st: dict[str, Any], said: str, n: int, ok: int, transport: str, endpoints: Endpoints | None) -> str:
    errors = {k: v for k, v in st["errors"].items() if v}
    head = f"{n} datagrams, {ok} decoded, 0 frames of data"
    if not errors:
        where = (f"multicast {endpoints.group}:{endpoints.data_port} joined on "
                 f"{endpoints.local_address}" if endpoints and endpoints.multicast
                 else "unicast to the command socket")
        return (f"{head}: {said}, but no frame came ({transport}: {where}). Check that Motive "
                "is streaming (not paused) and, in multicast, that local_address is this "
                "host's NIC facing Motive and the group and data port match Motive's.")
    kinds = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in
                      sorted(errors.items(), key=lambda kv: -kv[1]))
    used = st["natnet_version"]
    used_short = ".".join(used.split(".")[:2]) if used else None
    fits = {k: v for k, v in st["versions_seen"].items() if k != "none"}
    if fits:
        best = max(fits, key=fits.get)
        source = {"server": "from the server info", "settings": "from natnet_version"}.get(
            st["version_from"], "")
        advertised = st["versions_advertised"]
        told = f"; the server advertised {', '.join(advertised)}" if advertised else ""
        return (f"{head}: {kinds}. The frames read exactly as NatNet {best}, but the client "
                f"decodes NatNet {used_short} ({source}{told}). Set "
                f"pose_source.settings.natnet_version to a {best} version (e.g. "
                f"\"{best.split('-')[0]}\"), or check which server streams to this port.")
    if used is None:
        return (f"{head}: {kinds}. No NatNet version is known ({said}); set "
                "pose_source.settings.natnet_version or let the handshake reach Motive.")
    return (f"{head}: {kinds}, and no known NatNet layout reads them: something other "
            f"than Motive sends to this port, or the datagrams are damaged ({said}; "
            f"last error: {st['last_error'] or 'none'}).")


def _bodies_report(st: dict[str, Any], frames: int, known_bodies: list[str]) -> str:
    problems = []
    if st["unresolved_bodies"]:
        known = known_bodies
        problems.append(f"bodies {st['unresolved_bodies']} are not in Motive's model "
                        f"definitions (known: {known or 'none yet'})")
    ids = set(st["rigid_body_ids_seen"])
    for key, rb_id in st["bodies"].items():
        t = st["body_tracking"].get(key, {"tracked": 0, "untracked": 0})
        if rb_id not in ids:
            problems.append(f"{key!r} (streaming id {rb_id}) is in no frame (ids seen: "
                            f"{sorted(ids) or 'none'})")
        elif t["tracked"] == 0:
            problems.append(f"{key!r} (id {rb_id}) is streamed but never tracked "
                            f"({t['untracked']} frames with tracking valid off)")
    lead = f"{frames} frames of data, {st['frames_delivered']} delivered"
    if not problems:
        return f"{lead}; every robot's body has been tracked. Poses are arriving."
    return f"{lead}, but " + "; ".join(problems) + "."

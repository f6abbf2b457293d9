"""``NatNetPoseSource``: OptiTrack Motive as a fleetctl pose source.

start() does the handshake on the caller's thread (server info, model
definitions), then a receive thread turns every new frame into a
:class:`fleetctl.PoseFrame` and puts it in a one-frame mailbox, which ``latest()``
reads without waiting and ``wait_frame()`` waits on (``pacing: frames``: a tick
as each frame arrives, no polling).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import structlog
from fleetctl_adapters.natnet.bodies import RigidBody
from fleetctl_adapters.natnet.client import Endpoints, NatNetClient
from fleetctl_adapters.natnet.clock_sync import ClockSync, ticks_to_ns
from fleetctl_adapters.natnet.decode import FrameOfData
from fleetctl_adapters.natnet.diagnosis import diagnose
from fleetctl_adapters.natnet.dispatch import PacketDecoder
from fleetctl_adapters.natnet.mailbox import FrameMailbox
from fleetctl_adapters.natnet.messages import ServerInfo
from fleetctl_adapters.natnet.modeldef import ModelDefinitions
from fleetctl_adapters.natnet.planar import PlanarMapping
from fleetctl_adapters.natnet.protocol import (
    DEFAULT_DATA_PORT,
    DEFAULT_MULTICAST_GROUP,
    Version,
    supported,
)
from fleetctl_adapters.natnet.sequence import FrameSequence
from fleetctl_adapters.natnet.settings import NatNetSettings

from fleetctl import (
    EMPTY_FRAME,
    AdapterContext,
    BodyPose,
    PoseFrame,
    PoseSourceBase,
    PoseSourceError,
)

log = structlog.get_logger(__name__)

#: What an untracked or unusable body reports: its pose must not be used.
UNTRACKED = BodyPose(math.nan, math.nan, math.nan, False)


class NatNetPoseSource(PoseSourceBase):
    """Poses of the fleet's rigid bodies from Motive over NatNet 2.x–4.x.

    ``PoseFrame.bodies`` is keyed by each robot's ``body`` (its id if unset): a
    rigid-body name from the model definitions, or a streaming id written in
    digits when no body has that name. Untracked bodies are ``valid=False``;
    bodies missing from a frame are absent.
    """

    Settings = NatNetSettings

    def __init__(self, settings: NatNetSettings | Mapping[str, Any] | None,
                 context: AdapterContext) -> None:
        super().__init__()
        if not isinstance(settings, NatNetSettings):
            settings = NatNetSettings.model_validate(dict(settings or {}))
        self.settings = settings
        self._now_ns = context.clock.now_ns
        self._keys = [r.body if getattr(r, "body", None) is not None else r.id
                      for r in context.fleet.robots]
        self._mapping = PlanarMapping(settings.up_axis, settings.forward_axis)
        self._decoder = PacketDecoder()
        self._sync = ClockSync(window_ns=int(settings.clock_window_s * 1e9))
        self._sequence = FrameSequence()
        self._client: NatNetClient | None = None
        self._mailbox = FrameMailbox(EMPTY_FRAME)
        self._listeners: list[Callable[[PoseFrame], None]] = []
        self.server_info: ServerInfo | None = None
        self.model_definitions: ModelDefinitions | None = None
        self._names: dict[int, str] = {}
        self._wanted: tuple[tuple[str, int], ...] = ()
        self._unresolved: tuple[str, ...] = tuple(self._keys)
        self._frequency: int | None = settings.clock_frequency_hz
        self._endpoints: Endpoints | None = None
        self._last_frame_ns: int | None = None
        self.frames_received = 0
        self.frames_delivered = 0
        self.unknown_bodies = 0
        self.model_definitions_received = 0
        self._ids_seen: set[int] = set()
        self._tracking: dict[str, list[int]] = {k: [0, 0] for k in self._keys}  # valid, not
        self._version_from = "settings" if settings.version_override else None

    # ------------------------------------------------------------------ lifecycle

    def add_listener(self, callback: Callable[[PoseFrame], None]) -> None:
        """Call ``callback(frame)`` for every delivered frame, on the receive thread
        (keep it quick; ``latest()`` is the loop's way to read poses)."""
        self._listeners.append(callback)

    def _start(self) -> None:
        if self._client is not None:
            raise PoseSourceError("NatNet pose source already started")
        s = self.settings
        client = NatNetClient(self._decoder, self._now_ns, self._on_frame, self._on_models)
        self._client = client
        try:
            client.open_command(s.server, s.command_port, s.local_address, s.receive_buffer_bytes)
            info = client.handshake(s.connect_timeout_s) if s.handshake else None
            self._use_version(info)
            if info is not None:
                self._fetch_models(client)
            self._endpoints = self._choose_endpoints(info)
            client.open_data(self._endpoints)
        except OSError as exc:
            client.close()
            raise PoseSourceError(f"NatNet: cannot open sockets for {s.server}: {exc}") from exc
        except PoseSourceError:
            client.close()
            raise
        self._resolve()
        client.start()
        log.info("natnet started", server=s.server, version=str(self._decoder.version),
                 multicast=self._endpoints.multicast, bodies=dict(self._wanted))

    def _use_version(self, info: ServerInfo | None) -> None:
        """Take the version (and tick frequency) from the server, else from config."""
        s = self.settings
        if info is None:
            if s.version_override is None:
                raise PoseSourceError(
                    f"NatNet: no NAT_SERVERINFO from {s.server}:{s.command_port} within "
                    f"{s.connect_timeout_s} s (is streaming enabled in Motive?)")
            if s.handshake:
                log.warning("natnet server did not answer; using configured version",
                            version=s.natnet_version)
            self._decoder.version = s.version_override
            self._version_from = "settings"
            return
        if not supported(info.natnet_version):
            raise PoseSourceError(f"NatNet: server speaks NatNet {info.natnet_version}, "
                                  "supported are 2.0 to 4.x")
        if s.version_override and s.version_override[:2] != info.natnet_version[:2]:
            log.warning("natnet server version differs from natnet_version; using the server's",
                        server=str(info.natnet_version), configured=s.natnet_version)
        self.server_info = info
        self._decoder.version = Version(*info.natnet_version)
        self._version_from = "server"
        if info.clock_frequency:
            self._frequency = info.clock_frequency

    def _fetch_models(self, client: NatNetClient) -> None:
        defs = client.fetch_model_definitions(self.settings.connect_timeout_s)
        if defs is None:
            log.warning("natnet: no model definitions yet; will keep asking")
            client.request_model_definitions()
        else:
            self._on_models(defs)

    def _choose_endpoints(self, info: ServerInfo | None) -> Endpoints:
        """Explicit settings win over what the server reports, which wins over defaults."""
        s = self.settings
        server_mc = info.is_multicast if info is not None else None
        multicast = s.multicast if s.multicast is not None else server_mc is not False
        if s.multicast is not None and server_mc is not None and s.multicast != server_mc:
            log.warning("natnet transport differs from the server's", configured_multicast=s.multicast,
                        server_multicast=server_mc)
        group = s.multicast_group or (info and info.multicast_group) or DEFAULT_MULTICAST_GROUP
        port = s.data_port if s.data_port is not None else \
            (info.data_port if info is not None and info.data_port else DEFAULT_DATA_PORT)
        if multicast and s.local_address == "0.0.0.0":
            log.warning("natnet joins multicast on any interface; set local_address to the NIC "
                        "facing Motive on a multi-homed host")
        return Endpoints(s.server, s.command_port, s.local_address, multicast, group, port,
                         s.receive_buffer_bytes, s.keepalive_interval_s)

    def _latest(self) -> PoseFrame:
        return self._mailbox.take()

    def wait_frame(self, deadline_ns: int) -> bool:
        """Block until a frame newer than the last ``latest()`` arrives (True) or until
        ``deadline_ns`` on the run's clock (False)."""
        self._check_open()
        return self._mailbox.wait((deadline_ns - self._now_ns()) * 1e-9)

    def wake(self) -> None:
        """End a pending ``wait_frame`` (the run is stopping)."""
        self._mailbox.wake()

    def _close(self) -> None:
        if self._client is not None:
            self._client.close()

    # ------------------------------------------------------------------ receive thread

    def _on_models(self, defs: ModelDefinitions) -> None:
        self.model_definitions = defs
        self.model_definitions_received += 1
        self._names = defs.names_by_id()
        self._resolve()

    def _resolve(self) -> None:
        """Map each robot's body key to a streaming id: by name first, then as digits."""
        by_name: dict[str, int] = {}
        for rb_id, name in self._names.items():
            by_name.setdefault(name, rb_id)
        wanted, unresolved = [], []
        for key in self._keys:
            if key in by_name:
                wanted.append((key, by_name[key]))
            elif key.isdigit():
                wanted.append((key, int(key)))
            else:
                unresolved.append(key)
        if unresolved and self.model_definitions is not None:
            log.warning("natnet bodies not in the model definitions", bodies=unresolved,
                        known=sorted(by_name))
        self._wanted, self._unresolved = tuple(wanted), tuple(unresolved)

    def _on_frame(self, frame: FrameOfData, receive_ns: int) -> None:
        self.frames_received += 1
        capture_ns, latency, order_ns = self._timing(frame, receive_ns)
        if not self._sequence.accept(frame.frame_number, capture_ns, order_ns):
            return
        out = PoseFrame(self._bodies(frame), capture_ns, receive_ns, frame.frame_number, latency)
        self._mailbox.put(out)  # the loop's latest() takes it, a waiting loop wakes
        self._last_frame_ns = receive_ns
        self.frames_delivered += 1
        if frame.tracked_models_changed and self._client is not None:
            self._client.request_model_definitions()
        for callback in self._listeners:
            callback(out)

    def _timing(self, frame: FrameOfData, receive_ns: int) -> tuple[int, dict[str, float], int | None]:
        """(capture time on the host clock, latencies in s, send order) of one frame.

        The send order tells a late datagram from a looped take (sequence.py): the
        transmit stamp when there is one, else the host-mapped capture time.
        """
        f = self._frequency
        tx = frame.transmit_ticks
        if tx and f:  # NatNet 3.0+: the hardware stamps
            tx_ns = ticks_to_ns(tx, f)
            offset = self._sync.update(receive_ns, tx_ns)
            mid, rcv = frame.mid_exposure_ticks, frame.data_received_ticks
            latency = {"motive": (tx - rcv) / f if rcv else 0.0,
                       "transit": (receive_ns - tx_ns - offset) * 1e-9}
            if mid:
                latency["camera"] = (rcv - mid) / f
            # mid-exposure 0: the cameras give no exposure time; take the next best stamp
            return ticks_to_ns(mid or rcv or tx, f) + offset, latency, tx_ns
        if frame.timestamp is not None:  # 2.6+: seconds since Motive started
            ts_ns = round(frame.timestamp * 1e9)
            # a looped take's timestamp jumps back, which resets the sync: capture ≈ now
            capture = ts_ns + self._sync.update(receive_ns, ts_ns)
            return capture, {}, capture
        return receive_ns, {}, None

    def _bodies(self, frame: FrameOfData) -> dict[str, BodyPose]:
        by_id = {rb.id: rb for rb in frame.rigid_bodies}
        if len(self._ids_seen) < 256:
            self._ids_seen.update(by_id)
        if self._names and any(i not in self._names for i in by_id):
            self.unknown_bodies += 1
            if self._client is not None:
                self._client.request_model_definitions()
        elif self.model_definitions is None and self.server_info is not None and self._client:
            self._client.request_model_definitions()  # still waiting for the first ones
        out = {}
        for key, rb_id in self._wanted:
            rb = by_id.get(rb_id)
            if rb is not None:
                out[key] = pose = self._body_pose(rb)
                self._tracking[key][0 if pose.valid else 1] += 1
        return out

    def _body_pose(self, rb: RigidBody) -> BodyPose:
        """The control-frame pose, or UNTRACKED when Motive lost the body (it still
        sends a stale, non-zero pose) or the pose is not finite."""
        if not rb.tracking_valid:
            return UNTRACKED
        planar = self._mapping(rb.position, rb.orientation)
        if planar is None or not all(map(math.isfinite, planar)):
            return UNTRACKED
        return BodyPose(planar[0], planar[1], planar[2], True)

    # ------------------------------------------------------------------ status

    def status(self) -> dict[str, Any]:
        """Counters and state, JSON-friendly (the recorder writes them)."""
        now = self._now_ns()
        last = self._last_frame_ns
        age = (now - last) * 1e-9 if last is not None else None
        seq, client, info, dec = self._sequence, self._client, self.server_info, self._decoder
        errors = dict(self._decoder.errors)
        return {
            "stale": age is None or age > self.settings.stale_timeout_s,
            "last_frame_age_s": age,
            "frames_received": self.frames_received,
            "frames_delivered": self.frames_delivered,
            "last_frame_number": seq.last_number,
            "dropped": seq.dropped,
            "reordered": seq.reordered,
            "duplicates": seq.duplicates,
            "restarts": seq.restarts,
            "errors": errors,
            "errors_total": sum(errors.values()),
            "last_error": self._decoder.last_error,
            "unknown_bodies": self.unknown_bodies,
            "unresolved_bodies": list(self._unresolved),
            "bodies": dict(self._wanted),
            "clock_offset_ns": self._sync.offset_ns,
            "clock_resets": self._sync.resets,
            "clock_frequency_hz": self._frequency,
            "natnet_version": str(self._decoder.version) if self._decoder.version else None,
            "server": _server_dict(info),
            "transport": None if self._endpoints is None else
            ("multicast" if self._endpoints.multicast else "unicast"),
            "data_port": client.data_port if client is not None else None,
            "socket_errors": client.socket_errors if client is not None else 0,
            "callback_errors": client.callback_errors if client is not None else 0,
            "datagrams": client.datagrams if client is not None else 0,
            "model_definitions": self.model_definitions_received,
            # start-up diagnostics: what arrived, whatever it was
            "datagrams_received": dec.datagrams,
            "datagrams_decoded": sum(dec.decoded.values()),
            "decoded": dict(dec.decoded),
            "version_from": self._version_from,
            "versions_advertised": list(dec.versions_advertised),
            "versions_seen": dict(dec.versions_seen),
            "rigid_body_ids_seen": sorted(self._ids_seen),
            "body_tracking": {k: {"tracked": v[0], "untracked": v[1]}
                              for k, v in self._tracking.items()},
        }

    def describe_failure(self) -> str:
        """One paragraph, for a person: why no tracked pose has arrived (or that poses
        do arrive), from what did arrive. Safe to call at any time, from any thread."""
        return diagnose(self.status(), self.settings, self._endpoints, started=self._client is not None,
                        known_bodies=sorted(set(self._names.values())))


def _server_dict(info: ServerInfo | None) -> dict[str, Any] | None:
    if info is None:
        return None
    return {
        "app": info.app_name,
        "app_version": ".".join(map(str, info.app_version)),
        "natnet_version": str(info.natnet_version),
        "clock_frequency_hz": info.clock_frequency,
        "data_port": info.data_port,
        "multicast": info.is_multicast,
        "multicast_group": info.multicast_group,
    }

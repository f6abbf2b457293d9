"""A whole fake lab on loopback: one emulated AmigoBot per robot of a fleet file (ARIA over
TCP) and a Motive-like NatNet streamer whose rigid bodies are those robots' true poses.

fleetctl then runs the fleet over the real protocols, exactly as it would in the lab:

    python -m tools.fakelab --fleet config/lab4.yaml
    fleetctl run --fleet config/lab4.yaml --limits 0.4 0.8     # in another terminal

Robots start at the fleet's ``sim.initial`` poses. The lab answers on the real hardware's
ports (NatNet 1510, robots 8101, 8102, ...) on 127.0.0.1, where config/lab4.yaml points;
``--write-fleet`` writes the fleet file pointed at this lab (for other ports, ``0`` = free).

Rehearse faults from the console (type ``help``), from another terminal through the
control port (``--control-port 1599``, then e.g. ``echo "hide R1" | nc 127.0.0.1 1599``;
every reply ends with a line holding a single "."), or from a ``--script`` file of
commands run at start (``sleep SECONDS`` between them). In Python the same commands go
through ``FakeLab.command("hide R1")``. After an interrupted run, ``reset`` puts every
robot back at its start pose, so the rehearsal can start again without restarting the lab.
"""

from __future__ import annotations

import argparse
import math
import selectors
import signal
import socket
import sys
import threading
from pathlib import Path
from typing import Any, ClassVar

import yaml

from fleetctl.config import parse_fleet
from tools.amigobot_emulator import AmigoBotEmulator
from tools.natnet_streamer import NatNetStreamer, add_mocap_options, mocap_options

HELP = """commands (ROBOT: a robot id such as R1, its number from 1, its body name, or all):
  status                     stream, bodies and links at a glance
  pose [ROBOT]               true pose (x m, y m, theta rad) and commanded (v, w)
  hide ROBOT [absent]        Motive loses the body: streamed as not tracked
                             (absent: left out of the frames altogether)
  show ROBOT                 the body is tracked again
  stream off | stream on     stop / start the NatNet frames (commands still answered)
  drop ROBOT [SECONDS]       close the robot's TCP connection; with SECONDS, refuse
                             reconnections for that long
  restore ROBOT              accept connections again (ends a drop early)
  corrupt ROBOT SECONDS [WHERE]
                             flip a bit in every frame the robot sends for SECONDS;
                             WHERE: any (default), header, length, payload, or a
                             comma list such as header,length
  reset [ROBOT]              carry the robot (default all) back to its start pose, at rest
  clear                      undo every fault: bodies shown, stream on, links restored
  sleep SECONDS              wait (for scripts)
  help                       this list
  quit                       stop the fake lab (on the control port: close the connection)"""

#: The end of every reply on the control port: a line holding a single ".".
END_OF_REPLY = "."


class FakeLab:
    """Emulated robots and a streamer for one fleet (``fleet_data``: the fleet file as a dict).

    :param mocap: extra NatNetStreamer options (noise, delay, loss, occlusions, loop).
    :param control_port: serve :meth:`command` on this TCP port of 127.0.0.1 (0: a
        free one, see :attr:`control_port`; None: no control port).
    :param script: a file of commands (one a line, ``#`` comments) run at start.
    :param output: where script replies go (a callable taking one line).
    :param body_offset: (forward m, left m, heading rad) of every rigid body from its
        robot: the pivot sits that far from the wheel axis, in the robot's frame, and the
        body's heading is turned by that much, as a body built carelessly in Motive.
    """

    def __init__(self, fleet_data: dict[str, Any], *, natnet_version: str = "3.0", mocap_hz: float = 120.0,
                 command_port: int = 0, base_port: int = 0, model: str = "amigo",
                 mocap: dict[str, Any] | None = None, control_port: int | None = None,
                 script: str | Path | None = None, output=print,
                 body_offset: tuple[float, float, float] = (0.0, 0.0, 0.0), **emulator_options):
        self.data = fleet_data
        self.body_offset = tuple(float(x) for x in body_offset)
        self.fleet = parse_fleet(yaml.safe_dump(fleet_data), "<fake lab>")[0]
        self.robots: dict[str, AmigoBotEmulator] = {}
        for k, r in enumerate(self.fleet.robots):
            port = base_port + k if base_port else 0
            self.robots[r.id] = AmigoBotEmulator(
                model, f"Amigo{k + 1}", port=port, initial_pose=self.fleet.start_pose(r.id), seed=k,
                **emulator_options,
            )
        bodies = {r.body_key: k + 1 for k, r in enumerate(self.fleet.robots)}
        self._body_robot = {r.body_key: r.id for r in self.fleet.robots}
        self._robot_body = {rid: body for body, rid in self._body_robot.items()}
        self.streamer = NatNetStreamer(bodies, self._feed, version=natnet_version, rate_hz=mocap_hz,
                                       command_port=command_port, **(mocap or {}))
        self._control_port_wanted = control_port
        self._control: socket.socket | None = None
        self._script = Path(script) if script is not None else None
        self._output = output
        self._closing = threading.Event()
        self._threads: list[threading.Thread] = []
        self._wake_r, self._wake_w = socket.socketpair()
        self.quit_requested = threading.Event()

    def _feed(self) -> dict[str, tuple[float, float, float]]:
        poses = {body: self.robots[rid].true_pose() for body, rid in self._body_robot.items()}
        fwd, left, turn = self.body_offset
        if fwd or left or turn:
            poses = {body: (x + fwd * math.cos(th) - left * math.sin(th), y + fwd * math.sin(th) + left * math.cos(th),
                            th + turn) for body, (x, y, th) in poses.items()}
        return poses

    def start(self) -> FakeLab:
        try:
            for robot in self.robots.values():
                robot.start()
            self.streamer.start()
            if self._control_port_wanted is not None:
                self._open_control(self._control_port_wanted)
            if self._script is not None:
                lines = self._script.read_text().splitlines()
                self._spawn(lambda: self._run_script(lines), "script")
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        self._closing.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=2.0)
        self._threads.clear()
        for sock in (self._control, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        self._control = None
        self.streamer.close()
        for robot in self.robots.values():
            robot.close()

    def __enter__(self) -> FakeLab:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ commands

    def command(self, text: str) -> str:
        """Run one console command (see :data:`HELP`); return its reply. Errors come back
        as a reply starting with ``error:``, never as an exception; ``quit`` sets
        :attr:`quit_requested`."""
        words = text.split("#", 1)[0].split()
        if not words:
            return ""
        verb, args = words[0].lower(), words[1:]
        handler = self._COMMANDS.get(verb)
        if handler is None:
            return f"error: unknown command {verb!r}; try help"
        try:
            return handler(self, args)
        except (IndexError, ValueError, KeyError) as exc:
            detail = exc.args[0] if exc.args else type(exc).__name__
            return f"error: {detail}; try help"

    def _pick(self, name: str) -> list[str]:
        """Robot ids meant by ``name``: an id, a number from 1, a body name, or all."""
        ids = list(self.robots)
        if name.lower() == "all":
            return ids
        if name in self.robots:
            return [name]
        if name in self._body_robot:
            return [self._body_robot[name]]
        if name.isdigit() and 1 <= int(name) <= len(ids):
            return [ids[int(name) - 1]]
        raise KeyError(f"no robot {name!r} (robots: {', '.join(ids)})")

    def _help(self, args: list[str]) -> str:
        return HELP

    def _status(self, args: list[str]) -> str:
        s = self.streamer
        lines = [f"NatNet {'.'.join(map(str, s.version))} on 127.0.0.1:{s.command_port}: "
                 f"stream {'on' if s.streaming else 'off'}, {s.frames_sent} frames sent"
                 + (f", {s.frames_lost} lost" if s.frames_lost else "")]
        for rid, robot in self.robots.items():
            body = self._robot_body[rid]
            hidden = s.is_hidden(body)
            link = "dropped" if robot._dropped else "connected" if robot.client_connected else "waiting"
            lines.append(f"{rid}: body {body}{f' ({hidden})' if hidden else ''}, link {robot.url} "
                         f"{link}, session {'open' if robot.is_open else 'closed'}")
        return "\n".join(lines)

    def _pose(self, args: list[str]) -> str:
        out = []
        for rid in self._pick(args[0] if args else "all"):
            robot = self.robots[rid]
            x, y, th = robot.true_pose()
            v, w = robot.commanded()
            out.append(f"{rid}: pose ({x:.4f}, {y:.4f}, {th:.4f}) commanded ({v:.3f}, {w:.3f})")
        return "\n".join(out)

    def _hide(self, args: list[str]) -> str:
        absent = len(args) > 1 and args[1].lower() == "absent"
        if len(args) > 1 and not absent:
            raise ValueError(f"hide ROBOT [absent], got {' '.join(args)!r}")
        for rid in self._pick(args[0]):
            body = self._robot_body[rid]
            (self.streamer.set_present if absent else self.streamer.set_tracked)(body, False)
        return "ok"

    def _show(self, args: list[str]) -> str:
        for rid in self._pick(args[0]):
            body = self._robot_body[rid]
            self.streamer.set_present(body, True)
            self.streamer.set_tracked(body, True)
        return "ok"

    def _stream(self, args: list[str]) -> str:
        state = args[0].lower() if args else ""
        if state in ("off", "stop"):
            self.streamer.stop_stream()
        elif state in ("on", "start"):
            self.streamer.resume_stream()
        else:
            raise ValueError("stream off | stream on")
        return "ok"

    def _drop(self, args: list[str]) -> str:
        seconds = float(args[1]) if len(args) > 1 else 0.0
        for rid in self._pick(args[0]):
            robot = self.robots[rid]
            if seconds > 0:
                robot.drop_link(seconds)
            else:
                robot.disconnect()
        return "ok"

    def _restore(self, args: list[str]) -> str:
        for rid in self._pick(args[0]):
            self.robots[rid].restore_link()
        return "ok"

    def _corrupt(self, args: list[str]) -> str:
        seconds = float(args[1])
        where = args[2] if len(args) > 2 else "any"
        if not math.isfinite(seconds) or seconds <= 0:
            raise ValueError(f"SECONDS must be positive, got {args[1]}")
        for rid in self._pick(args[0]):
            self.robots[rid].corrupt(0.0, 0, where, seconds=seconds)
        return "ok"

    def _reset(self, args: list[str]) -> str:
        for rid in self._pick(args[0] if args else "all"):
            self.robots[rid].reset()
        return "ok"

    def _clear(self, args: list[str]) -> str:
        for rid, robot in self.robots.items():
            body = self._robot_body[rid]
            self.streamer.set_present(body, True)
            self.streamer.set_tracked(body, True)
            robot.restore_link()
            robot.corrupt(0.0, 0)
        self.streamer.resume_stream()
        return "ok"

    def _sleep(self, args: list[str]) -> str:
        seconds = float(args[0])
        if not 0 <= seconds < 86400:
            raise ValueError(f"sleep SECONDS, got {args[0]}")
        self._closing.wait(seconds)  # a closing lab ends the wait
        return "ok"

    def _quit(self, args: list[str]) -> str:
        self.quit_requested.set()
        return "bye"

    _COMMANDS: ClassVar[dict[str, Any]] = {
        "help": _help, "status": _status, "pose": _pose, "hide": _hide, "show": _show,
        "stream": _stream, "drop": _drop, "restore": _restore, "corrupt": _corrupt,
        "reset": _reset, "clear": _clear, "sleep": _sleep, "quit": _quit, "exit": _quit,
    }

    # ------------------------------------------------------------------ script and control port

    def _spawn(self, target, name: str) -> None:
        thread = threading.Thread(target=target, name=f"fakelab-{name}", daemon=True)
        thread.start()
        self._threads.append(thread)

    def _run_script(self, lines: list[str]) -> None:
        for line in lines:
            if self._closing.is_set():
                return
            if line.split("#", 1)[0].strip():
                self._output(f"script> {line.strip()}\n{self.command(line)}")
            if self.quit_requested.is_set():
                return

    @property
    def control_port(self) -> int | None:
        return self._control.getsockname()[1] if self._control is not None else None

    def _open_control(self, port: int) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("127.0.0.1", port))
            sock.listen(4)
        except OSError:
            sock.close()
            raise
        sock.setblocking(False)
        self._control = sock
        self._spawn(self._serve_control, "control")

    def _serve_control(self) -> None:
        """Line-based commands from any number of local TCP clients, one thread."""
        buffers: dict[socket.socket, bytes] = {}
        with selectors.DefaultSelector() as sel:
            sel.register(self._control, selectors.EVENT_READ)
            sel.register(self._wake_r, selectors.EVENT_READ)
            try:
                while not self._closing.is_set():
                    for key, _ in sel.select(0.5):
                        sock = key.fileobj
                        if sock is self._wake_r:
                            return
                        if sock is self._control:
                            try:
                                conn, _ = self._control.accept()
                            except OSError:
                                continue
                            conn.setblocking(True)
                            conn.settimeout(2.0)  # a client that stops reading cannot hang us
                            buffers[conn] = b""
                            sel.register(conn, selectors.EVENT_READ)
                            continue
                        if not self._control_input(sock, buffers):
                            sel.unregister(sock)
                            buffers.pop(sock, None)
                            sock.close()
            finally:
                for conn in buffers:
                    conn.close()

    def _control_input(self, conn: socket.socket, buffers: dict[socket.socket, bytes]) -> bool:
        """Handle what one client sent; False when it is gone or said quit."""
        try:
            data = conn.recv(4096)
        except OSError:
            return False
        if not data:
            return False
        buffers[conn] += data
        while b"\n" in buffers[conn]:
            line, buffers[conn] = buffers[conn].split(b"\n", 1)
            text = line.decode(errors="replace").strip()
            if text.split()[:1] in (["quit"], ["exit"]):  # on the control port: hang up only
                self._reply(conn, "bye")
                return False
            if not self._reply(conn, self.command(text)):
                return False
        return len(buffers[conn]) <= 4096  # no line end in sight: not a console client

    def _reply(self, conn: socket.socket, text: str) -> bool:
        try:
            conn.sendall(((text + "\n") if text else "").encode() + f"{END_OF_REPLY}\n".encode())
            return True
        except OSError:
            return False

    # ------------------------------------------------------------------ fleet file

    def fleet_data(self, **safety: Any) -> dict[str, Any]:
        """The fleet file pointed at this lab: NatNet on the streamer, ARIA on the emulators."""
        data = yaml.safe_load(yaml.safe_dump(self.data))
        data["pose_source"] = {"kind": "natnet", "settings": {
            "server": "127.0.0.1", "command_port": self.streamer.command_port, "multicast": False}}
        link = data.get("robot_link", {})
        settings = link.get("settings", {}) if link.get("kind") == "aria" else {}
        # 20 setpoints/s is within what 9600 baud carries (about 23/s) and keeps the lag small
        data["robot_link"] = {"kind": "aria", "settings": {"command_rate_hz": 20.0, **settings}}
        for robot in data["robots"]:
            robot["link"] = self.robots[robot["id"]].url
        if safety:
            data["safety"] = {**data.get("safety", {}), **safety}
        return data

    def write_fleet(self, path: str | Path, **safety: Any) -> Path:
        path = Path(path)
        path.write_text(yaml.safe_dump(self.fleet_data(**safety), sort_keys=False))
        return path


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m tools.fakelab", description=__doc__,
                                     epilog="console " + HELP,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--fleet", required=True, help="fleet file whose robots to emulate")
    parser.add_argument("--write-fleet", metavar="PATH",
                        help="write the fleet file pointed at this lab here")
    parser.add_argument("--natnet-version", default="3.0", metavar="VERSION",
                        help="NatNet version of the stream, 2.5 to 4.2 (3.0)")
    parser.add_argument("--mocap-rate", type=float, default=120.0, metavar="HZ",
                        help="mocap frames per second (120)")
    parser.add_argument("--command-port", type=int, default=1510, metavar="PORT",
                        help="NatNet command port (1510; 0 = a free one)")
    parser.add_argument("--base-port", type=int, default=8101, metavar="PORT",
                        help="first robot's TCP port, the next ones follow (8101; 0 = free ones)")
    parser.add_argument("--model", choices=("amigo", "amigo-sh"), default="amigo",
                        help="AmigoBot firmware to emulate (amigo)")
    parser.add_argument("--control-port", type=int, default=None, metavar="PORT",
                        help="also take console commands on this TCP port of 127.0.0.1 "
                             "(0 = a free one; default none)")
    parser.add_argument("--script", metavar="FILE",
                        help="run the console commands in FILE at start (sleep SECONDS between)")
    parser.add_argument("--body-offset", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                        metavar=("FORWARD", "LEFT", "HEADING"),
                        help="every rigid body's pivot this far from the wheel axis (m, robot frame) "
                             "and its heading turned by HEADING rad: rehearse fleetctl probe --calibrate")
    add_mocap_options(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    data = yaml.safe_load(Path(args.fleet).read_text())

    def say(text: str) -> None:
        print(text, flush=True)

    lab = FakeLab(data, natnet_version=args.natnet_version, mocap_hz=args.mocap_rate,
                  command_port=args.command_port, base_port=args.base_port, model=args.model,
                  mocap=mocap_options(args), control_port=args.control_port, script=args.script,
                  output=say, body_offset=args.body_offset)

    def stop(*_: object) -> None:
        raise KeyboardInterrupt  # ends a blocking read of the console, too

    signal.signal(signal.SIGTERM, stop)
    try:
        lab.start()
    except OSError as exc:
        print(f"error: cannot open the fake lab's ports: {exc} (another lab running? try --base-port 0)",
              file=sys.stderr)
        return 1
    try:
        written = f"; fleet written to {lab.write_fleet(args.write_fleet)}" if args.write_fleet else ""
        control = f"; control port 127.0.0.1:{lab.control_port}" if lab.control_port else ""
        say(f"fake lab up: NatNet on 127.0.0.1:{lab.streamer.command_port}, robots on "
            + ", ".join(r.url for r in lab.robots.values()) + control + written)
        say("type 'help' for the fault commands; Ctrl-C to stop")
        for line in sys.stdin:
            reply = lab.command(line)
            if reply:
                say(reply)
            if lab.quit_requested.is_set():
                break
        else:  # stdin closed (run in the background): serve until killed or told to quit
            while not lab.quit_requested.wait(0.5):
                pass
    except KeyboardInterrupt:
        pass
    finally:
        lab.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""A whole fake lab on loopback: one emulated AmigoBot per robot of a fleet file (ARIA over
TCP) and a Motive-like NatNet streamer whose rigid bodies are those robots' true poses.

fleetctl then runs the fleet over the real protocols, exactly as it would in the lab:

    python -m tools.fakelab --fleet config/lab4.yaml
    fleetctl run --fleet config/lab4.yaml --limits 0.4 0.8     # in another terminal

Robots start at the fleet's ``sim.initial`` poses. The lab answers on the real hardware's
ports (NatNet 1510, robots 8101, 8102, ...) on 127.0.0.1, where config/lab4.yaml points;
``--write-fleet`` writes the fleet file pointed at this lab (for other ports, ``0`` = free).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path
from typing import Any

import yaml

from fleetctl.config import parse_fleet
from tools.amigobot_emulator import AmigoBotEmulator
from tools.natnet_streamer import NatNetStreamer


class FakeLab:
    """Emulated robots and a streamer for one fleet (``fleet_data``: the fleet file as a dict)."""

    def __init__(self, fleet_data: dict[str, Any], *, natnet_version: str = "3.0", mocap_hz: float = 120.0,
                 command_port: int = 0, base_port: int = 0, model: str = "amigo", **emulator_options):
        self.data = fleet_data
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
        self.streamer = NatNetStreamer(bodies, self._feed, version=natnet_version, rate_hz=mocap_hz,
                                       command_port=command_port)

    def _feed(self) -> dict[str, tuple[float, float, float]]:
        return {body: self.robots[rid].true_pose() for body, rid in self._body_robot.items()}

    def start(self) -> FakeLab:
        try:
            for robot in self.robots.values():
                robot.start()
            self.streamer.start()
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        self.streamer.close()
        for robot in self.robots.values():
            robot.close()

    def __enter__(self) -> FakeLab:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.fakelab", description=__doc__.splitlines()[0])
    parser.add_argument("--fleet", required=True, help="fleet file whose robots to emulate")
    parser.add_argument("--write-fleet", help="write the fleet file pointed at this lab here")
    parser.add_argument("--natnet-version", default="3.0")
    parser.add_argument("--command-port", type=int, default=1510, help="NatNet command port (1510)")
    parser.add_argument("--base-port", type=int, default=8101, help="first robot's TCP port (8101)")
    parser.add_argument("--model", choices=("amigo", "amigo-sh"), default="amigo")
    args = parser.parse_args(argv)
    data = yaml.safe_load(Path(args.fleet).read_text())
    lab = FakeLab(data, natnet_version=args.natnet_version, command_port=args.command_port,
                  base_port=args.base_port, model=args.model)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        lab.start()
    except OSError as exc:
        print(f"error: cannot open the fake lab's ports: {exc} (another lab running? try --base-port 0)",
              file=sys.stderr)
        return 1
    try:
        written = f"; fleet written to {lab.write_fleet(args.write_fleet)}" if args.write_fleet else ""
        print(f"fake lab up: NatNet on 127.0.0.1:{lab.streamer.command_port}, robots on "
              + ", ".join(r.url for r in lab.robots.values()) + written, flush=True)
        done.wait()
    except KeyboardInterrupt:
        pass
    finally:
        lab.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

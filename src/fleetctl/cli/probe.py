"""``fleetctl probe``: what the lab answers before a run, and (``--calibrate``) how each
rigid body sits on its robot.

Without ``--calibrate`` nothing moves: the command listens to the mocap (which bodies it
streams, which fleet robot maps to which, which are missing) and connects each robot's
link (its model, battery, motors). With ``--calibrate`` it drives one robot at a time,
slowly: a few cm forward, then a quarter turn in place. The direction of travel gives the
angle between the mocap heading and the robot's; the circle the tracked pivot draws while
the robot turns about its wheel axis gives the pivot's offset from that axis. Both should
be zero (the control frame takes the body's pose as the wheel-axis pose): the command says
what to change in Motive. Ctrl-C stops every robot at once.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import click
import numpy as np

from fleetctl.cli.options import fleet_option, load
from fleetctl.reasons import EXIT_ERROR, EXIT_INTERRUPTED, EXIT_OK

#: The calibration's motions: slow, short, well inside any AmigoBot's limits.
FORWARD_V, FORWARD_S = 0.05, 1.6  # m/s, s: 8 cm
TURN_W, TURN_S = 0.5, 3.2  # rad/s, s: 1.6 rad, about 92°
SETTLE_S = 0.6  # s at rest before a pose is averaged
SAMPLE_S = 0.01  # s between pose samples
#: An AmigoBot's footprint radius (33 x 28 cm) with its front point's circle, m, and the
#: free space kept beyond it while a robot calibrates, m.
BODY_RADIUS_M, CLEARANCE_M = 0.2, 0.05


@dataclass
class Calibration:
    """How a rigid body sits on its robot. heading_rad: mocap heading minus the direction
    of travel; forward_m, left_m: the tracked pivot from the wheel axis, robot frame."""

    robot: str
    body: str
    heading_rad: float
    forward_m: float
    left_m: float
    residual_m: float  # rms of the pivot circle fit

    def line(self) -> str:
        return (f"{self.robot} ({self.body}): heading offset {math.degrees(self.heading_rad):+.1f}°, "
                f"pivot offset {self.forward_m * 100:+.2f} cm forward, {self.left_m * 100:+.2f} cm left "
                f"(fit rms {self.residual_m * 1000:.1f} mm)")

    def fix(self) -> str:
        """What to change in Motive so the body's pose is the wheel-axis pose."""
        if abs(self.heading_rad) < math.radians(1) and math.hypot(self.forward_m, self.left_m) < 0.005:
            return f"  {self.body}: nothing to change (within 1° and 5 mm)"
        steps = []
        if math.hypot(self.forward_m, self.left_m) >= 0.005:
            steps.append(f"move the pivot {abs(self.forward_m) * 100:.1f} cm {'back' if self.forward_m > 0 else 'forward'}"
                         f" and {abs(self.left_m) * 100:.1f} cm {'right' if self.left_m > 0 else 'left'} (onto the wheel axis)")
        if abs(self.heading_rad) >= math.radians(1):
            steps.append(f"rotate the body {-math.degrees(self.heading_rad):+.1f}° about the vertical axis"
                         " (its forward axis along the direction the robot drives)")
        return (f"  {self.body}: in Motive's Builder pane, Modify tab, with the rigid body selected: "
                + "; ".join(steps) + "; then re-run `fleetctl probe --calibrate`")


@click.command("probe")
@fleet_option
@click.option("--calibrate", is_flag=True,
              help="Drive each robot a few cm and turn it in place (one at a time, slowly) to measure "
                   "its body's heading and pivot offsets.")
@click.option("--robot", "only", multiple=True, metavar="ID", help="Calibrate only this robot (repeatable).")
@click.option("--wait", "wait_s", type=click.FloatRange(min=0.1), default=3.0, show_default=True,
              help="Seconds to wait for the mocap to track every body.")
def probe(fleet_path: str, calibrate: bool, only: tuple[str, ...], wait_s: float) -> None:
    """What the lab answers: mocap bodies, robot links; with --calibrate, body offsets."""
    from fleetctl.session.adapters import open_adapters
    from fleetctl.clock import MonotonicClock

    fleet, _ = load(fleet_path, None)
    unknown = [rid for rid in only if rid not in fleet.ids]
    if unknown:
        raise click.BadParameter(f"no robot {', '.join(unknown)} in the fleet ({', '.join(fleet.ids)})",
                                 param_hint="--robot")
    clock = MonotonicClock()
    source, links, _, kinds = open_adapters(fleet, clock, dry_run=False)
    problems = 0
    try:
        source.start()
        tracked = _listen(fleet, source, wait_s)
        problems += _report_mocap(fleet, source, tracked, kinds[0], wait_s)
        connected = _report_links(fleet, links)
        problems += len(fleet.robots) - len(connected)
        if calibrate:
            chosen = [rid for rid in (only or fleet.ids) if rid in connected and tracked.get(rid)]
            skipped = [rid for rid in (only or fleet.ids) if rid not in chosen]
            if skipped:
                click.echo(f"calibration skips {', '.join(skipped)}: not tracked or not connected")
                problems += len(skipped)
            click.echo("calibrating one robot at a time (Ctrl-C stops every robot):")
            results = []
            for rid in chosen:
                result = _calibrate(fleet, source, links, rid)
                if result is None:
                    problems += 1
                    continue
                click.echo("  " + result.line())
                results.append(result)
            if results:
                click.echo("fix in Motive:")
                for result in results:
                    click.echo(result.fix())
    except KeyboardInterrupt:
        _stop_all(links)
        click.echo("stopped by the operator: every robot commanded to stop", err=True)
        sys.exit(EXIT_INTERRUPTED)
    finally:
        _stop_all(links)
        for link in links.values():
            link.close()
        source.close()
    sys.exit(EXIT_OK if problems == 0 else EXIT_ERROR)


def _report_links(fleet, links) -> list[str]:
    """Connect every robot's link and say what answered; the robots that connected."""
    connected = []
    for r in fleet.robots:
        link = links[r.id]
        try:
            link.connect()
        except Exception as exc:  # report every robot, whatever one of them does
            click.echo(f"robot {r.id}: link {r.link} does NOT connect: {type(exc).__name__}: {exc}")
            continue
        st = link.status()
        what = st.detail.split(";", 1)[0] if st.detail else type(link).__name__
        battery = f"battery {st.battery_v:.1f} V" if st.battery_v is not None else "battery not reported"
        click.echo(f"robot {r.id}: link {r.link} connects: {what}; {battery}; "
                   f"motors {'on' if st.motors_enabled else 'OFF'}")
        connected.append(r.id)
    return connected


def _stop_all(links) -> None:
    for link in links.values():
        try:
            link.stop()
        except Exception:  # a robot that is gone is stopped by its own watchdog
            pass


def _listen(fleet, source, wait_s: float) -> dict[str, bool]:
    """{robot id: tracked} once every body is tracked, or when ``wait_s`` has passed."""
    deadline = time.monotonic() + wait_s
    seen: dict[str, bool] = {r.id: False for r in fleet.robots}
    while time.monotonic() < deadline and not all(seen.values()):
        frame = source.latest()
        for r in fleet.robots:
            pose = frame.bodies.get(r.body_key)
            seen[r.id] = seen[r.id] or (pose is not None and pose.valid)
        time.sleep(SAMPLE_S)
    return seen


def _report_mocap(fleet, source, tracked: dict[str, bool], kind: str, wait_s: float) -> int:
    st = dict(source.status()) if hasattr(source, "status") else {}
    server = st.get("server") or {}
    head = f"mocap ({kind}):"
    if server:
        head += f" {server.get('app')} {server.get('app_version')}, NatNet {server.get('natnet_version')}"
    if st.get("transport"):
        head += f" over {st['transport']}"
    click.echo(head)
    ids = st.get("rigid_body_ids_seen")
    mapped = st.get("bodies") or {}
    if ids is not None:
        spare = sorted(set(ids) - set(mapped.values()))
        click.echo(f"  streams {len(ids)} rigid bodies: ids {ids}"
                   + (f"; not in the fleet: ids {spare}" if spare else ""))
    missing = 0
    for r in fleet.robots:
        rb = mapped.get(r.body_key)
        where = f"body {r.body_key!r}" + (f" (id {rb})" if rb is not None else "")
        if tracked.get(r.id):
            click.echo(f"  {r.id} -> {where}: tracked")
        else:
            missing += 1
            click.echo(f"  {r.id} -> {where}: MISSING (not tracked within {wait_s:g} s)")
    if missing and hasattr(source, "describe_failure"):
        click.echo("  " + source.describe_failure())
    return missing


def _samples(source, body: str, seconds: float, links=None, rid: str | None = None,
             command: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """(x, y, θ) rows of fresh tracked poses of ``body`` over ``seconds``, re-sending
    ``command`` to ``rid`` as it goes (so the link's keep-alive never lapses)."""
    rows, last = [], None
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if links is not None:
            links[rid].send(*command)
        frame = source.latest()
        pose = frame.bodies.get(body)
        if pose is not None and pose.valid and frame.capture_ns != last:
            rows.append((pose.x, pose.y, pose.theta))
            last = frame.capture_ns
        time.sleep(SAMPLE_S)
    return np.array(rows).reshape(-1, 3)


def _rest_pose(source, body: str) -> np.ndarray | None:
    rows = _samples(source, body, 0.3)
    if not len(rows):
        return None
    th = math.atan2(np.sin(rows[:, 2]).mean(), np.cos(rows[:, 2]).mean())
    return np.array([rows[:, 0].mean(), rows[:, 1].mean(), th])


def _room(fleet, source, rid: str, pose: np.ndarray) -> str | None:
    """Why driving ``rid`` 8 cm ahead and turning it is not safe now (None: it is)."""
    l = fleet.limit(fleet.robot(rid), "l")
    # the wheel axis after the forward motion; the turn sweeps a circle of radius l about it
    ahead = pose[:2] + FORWARD_V * FORWARD_S * np.array([math.cos(pose[2]), math.sin(pose[2])])
    fence = fleet.safety.geofence
    if fence is not None and fence.min is not None and fence.max is not None:
        keep = fence.margin + max(l, BODY_RADIUS_M) + CLEARANCE_M
        if np.any(ahead < np.array(fence.min) + keep) or np.any(ahead > np.array(fence.max) - keep):
            return f"too close to the geofence at ({pose[0]:.2f}, {pose[1]:.2f}) m"
    frame = source.latest()
    for other in fleet.robots:
        p = frame.bodies.get(other.body_key)
        if other.id == rid or p is None or not p.valid:
            continue
        gap = math.hypot(p.x - ahead[0], p.y - ahead[1])
        if gap < 2 * BODY_RADIUS_M + CLEARANCE_M:
            return f"{other.id} is {gap:.2f} m away"
    return None


def _calibrate(fleet, source, links, rid: str) -> Calibration | None:
    body = fleet.robot(rid).body_key
    p0 = _rest_pose(source, body)
    if p0 is None:
        click.echo(f"  {rid}: not tracked; skipped")
        return None
    why = _room(fleet, source, rid, p0)
    if why:
        click.echo(f"  {rid}: skipped, no room to move ({why})")
        return None
    try:
        _samples(source, body, FORWARD_S, links, rid, (FORWARD_V, 0.0))
        links[rid].stop()
        _samples(source, body, SETTLE_S, links, rid)
        p1 = _rest_pose(source, body)
        turn = _samples(source, body, TURN_S, links, rid, (0.0, TURN_W))
        links[rid].stop()
        turn = np.vstack([turn, _samples(source, body, SETTLE_S, links, rid)])
    finally:
        links[rid].stop()
    moved = p1[:2] - p0[:2]
    if np.hypot(*moved) < 0.02:
        click.echo(f"  {rid}: moved only {np.hypot(*moved) * 100:.1f} cm; motors on? skipped")
        return None
    travel = math.atan2(moved[1], moved[0])
    mean_heading = math.atan2(math.sin(p0[2]) + math.sin(p1[2]), math.cos(p0[2]) + math.cos(p1[2]))
    heading = _wrap(mean_heading - travel)
    # the robot turns about its wheel axis A: the tracked pivot p = A + R(θ) o, θ the true
    # heading (mocap heading less the offset just measured); least squares for A and o
    th = turn[:, 2] - heading
    c, s = np.cos(th), np.sin(th)
    n = len(turn)
    m = np.zeros((2 * n, 4))
    m[:n, 0], m[:n, 2], m[:n, 3] = 1.0, c, -s
    m[n:, 1], m[n:, 2], m[n:, 3] = 1.0, s, c
    b = np.concatenate([turn[:, 0], turn[:, 1]])
    sol, *_ = np.linalg.lstsq(m, b, rcond=None)
    residual = float(np.sqrt(np.mean((m @ sol - b) ** 2)))
    if np.ptp(np.unwrap(th)) < math.radians(45):
        click.echo(f"  {rid}: turned only {math.degrees(np.ptp(np.unwrap(th))):.0f}°; skipped")
        return None
    return Calibration(rid, body, heading, float(sol[2]), float(sol[3]), residual)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi

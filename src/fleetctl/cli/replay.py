"""``fleetctl replay LOG.mcap``: audit a recorded session.

Exit status as ``fleetctl run``: 0 every claim holds (and, with ``--recompute``, the law
reproduces every recorded command), 1 an unreadable file, 3 a claim failed (a robot
recorded in two places fails one) or a command differs, 6 the file is cut (a crash, a
full disk: no summary or footer), whatever the verdict of the part that was read. With ``--json`` an error is JSON too:
``{"error": {"type": ..., "message": ...}}``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from fleetctl.reasons import EXIT_CLAIM, EXIT_ERROR, EXIT_OK
from fleetctl.sinks.schemas import json_value

#: A recording cut short (no summary or footer): audited up to the break, never "ok".
EXIT_INCOMPLETE = 6


@click.command("replay")
@click.argument("log_path", metavar="LOG.mcap", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--plots", "plots_dir", type=click.Path(file_okay=False), default=None,
              help="Write trajectories, errors, controls and distances PNG plots into this folder.")
@click.option("--recompute", is_flag=True,
              help="Feed the recorded poses through the control law again and compare the commands.")
@click.option("--show", "listed", type=int, default=10, show_default=True,
              help="With --recompute: differences listed in full.")
@click.option("--compare-sim", is_flag=True,
              help="Simulate the same fleet from the recording's first measured poses and set the two side "
                   "by side (with --plots: compare_*.png overlays).")
def replay(log_path: str, as_json: bool, plots_dir: str | None, recompute: bool, listed: int,
           compare_sim: bool = False) -> None:
    """Audit a recording: metrics and verdict, safety events, plots, re-computation."""
    if not as_json:
        if not Path(log_path).is_file():
            raise click.BadParameter(f"{log_path!r} is not a file", param_hint="LOG.mcap")
        _replay(log_path, as_json, plots_dir, recompute, listed, compare_sim)
        return
    try:
        if not Path(log_path).is_file():
            raise FileNotFoundError(f"{log_path}: no such file")
        _replay(log_path, as_json, plots_dir, recompute, listed, compare_sim)
    except (SystemExit, click.exceptions.Exit):
        raise
    except Exception as exc:  # the caller parses stdout: the error is JSON as well
        click.echo(json.dumps({"error": {"type": type(exc).__name__, "message": str(exc)}}, indent=2))
        sys.exit(EXIT_ERROR)


def _replay(log_path: str, as_json: bool, plots_dir: str | None, recompute: bool, listed: int,
            compare_sim: bool = False) -> None:
    from fleetctl.audit.recompute import recompute as recompute_recording
    from fleetctl.sinks.reading import read_recording
    from fleetctl.audit.recording import series
    from fleetctl.audit.report import audit, report

    rec = read_recording(log_path)
    s = series(rec)
    v, jumps = audit(rec, s)
    out = report(rec, s, v, jumps)
    again = recompute_recording(rec, listed=max(listed, 0)) if recompute else None
    if again is not None:
        out["recompute"] = again.to_dict()
    comparison = None
    if compare_sim:
        from fleetctl.audit.compare import compare_sim as compare

        comparison = compare(rec, s)
        out["compare_sim"] = comparison.to_dict()
    if plots_dir:
        from fleetctl.audit.plots import write_plots

        avoid = rec.fleet.avoidance
        out["plots"] = [str(p) for p in write_plots(s, avoid.d, avoid.width, plots_dir, rec.fleet.claims)]
        if comparison is not None:
            from fleetctl.audit.compare import write_compare_plots

            out["plots"] += [str(p) for p in write_compare_plots(comparison, avoid.d, plots_dir)]
    if as_json:
        click.echo(json.dumps(out, indent=2, default=json_value))
    else:
        click.echo(format_report(rec, out, v, again, jumps))
        if comparison is not None:
            click.echo(comparison.format())
    failed = not v.ok or (again is not None and not again.identical)
    if not rec.complete:
        if not as_json:
            click.echo(f"exit {EXIT_INCOMPLETE}: the recording is cut ({rec.truncation}); "
                       "the figures above cover what was read", err=True)
        sys.exit(EXIT_INCOMPLETE)
    sys.exit(EXIT_CLAIM if failed else EXIT_OK)


def format_report(rec, out: dict, v, again, jumps) -> str:
    """The report as text: file, session, timing, pose jumps, the verdict, recompute, events, plots."""
    from fleetctl.cli.verdict import format_verdict

    lines = _header(out, jumps)
    lines.append(format_verdict(rec.fleet, v, out["stop_reason"] or "no stop recorded"))
    if again is not None:
        lines += _recompute_lines(again)
    lines += _event_lines(out["events"])
    if out.get("plots"):
        lines.append("plots: " + ", ".join(out["plots"]))
    return "\n".join(lines)


def _nominal(out: dict) -> str:
    """The rate asked for: fixed, or paced by the frames (with the ticks' intervals)."""
    rate = out["rate_hz"]
    if out.get("pacing") != "frames":
        return f"nominal {rate['nominal']:g} Hz"
    gaps = out.get("interval_ms")
    spread = f"; interval p50/p99/max {gaps['p50']:.2f} / {gaps['p99']:.2f} / {gaps['max']:.2f} ms" if gaps else ""
    return f"paced by the frames, expected at {rate['nominal']:g} Hz, at most {rate['max']:g} Hz{spread}"


def _header(out: dict, jumps) -> list[str]:
    ses, ticks = out["session"], out["ticks"]
    state = "complete" if out["complete"] else f"TRUNCATED: {out['truncation']}; every whole chunk was read"
    mode = "dry run" if ses["dry_run"] else "lab run"
    rate = out["rate_hz"]
    achieved = f"{rate['achieved']:.2f} Hz" if rate["achieved"] is not None else "n/a"
    late, comp = out["lateness_ms"], out["compute_ms"]
    gaps = f"{ticks['missing']} missing" if ticks["missing"] else "none missing"
    return [
        f"recording {out['file']} ({out['size_bytes'] / 1e6:.2f} MB): {state}",
        f"session: {ses['fleet']}, {mode}, poses {ses['pose_source']}, links {ses['robot_link']}; "
        f"fleetctl {ses['fleetctl_version']} on {ses['host']}, started {ses['started_utc']}",
        "robots: " + ", ".join(f"{r['id']} ({r['role']})" for r in out["robots"]),
        f"ticks: {ticks['recorded']} ({ticks['first']}–{ticks['last']}), {gaps}; "
        f"recorder dropped {ticks['recorder_dropped']}",
        f"duration {out['duration_s']:.2f} s; rate {achieved} achieved ({_nominal(out)}), "
        f"{out['overruns']} ticks later than a period",
        f"lateness p50/p90/p99/max {late['p50']:.3f} / {late['p90']:.3f} / {late['p99']:.3f} / {late['max']:.3f} ms; "
        f"compute p50/p99/max {comp['p50']:.3f} / {comp['p99']:.3f} / {comp['max']:.3f} ms",
        _saturation(out["verdict"]),
        *_jump_lines(jumps),
        "",
    ]


def _jump_lines(jumps) -> list[str]:
    if jumps.ok:
        return [f"pose jumps: {jumps.none_found()}"]
    return ["pose jumps (a robot recorded farther from its previous pose than its speed allows):",
            *(f"  {rid:<6} {j}" for rid, j in jumps.robots.items())]


def _saturation(v: dict) -> str:
    total, longest = v["saturated_s"], v.get("saturated_longest_s", {})
    hit = [rid for rid, s in total.items() if s > 0]
    if not hit:
        return "control saturation: none"
    return "control saturation (total, longest): " + ", ".join(
        f"{rid} {total[rid]:.2f} s, {longest.get(rid, 0.0):.2f} s" for rid in hit
    )


def _recompute_lines(again) -> list[str]:
    head = f"recompute: {again.ticks} ticks, {again.commands} commands through the control law: "
    if again.identical:
        lines = [head + "identical to the recorded ones, bit for bit"]
    else:
        lines = [head + f"{again.differing} differ"]
        for rid, st in again.per_robot.items():
            if st["differing_ticks"]:
                lines.append(
                    f"  {rid:<6} {st['differing_ticks']} ticks from tick {st['first_tick']}, "
                    f"max |Δv| {st['max_abs_dv']:.3e} m/s, max |Δw| {st['max_abs_dw']:.3e} rad/s"
                )
        for d in again.first:
            lines.append(
                f"  tick {d.tick} (t = {d.t:.3f} s) {d.robot}: recorded v={d.recorded[0]!r} w={d.recorded[1]!r}, "
                f"recomputed v={d.recomputed[0]!r} w={d.recomputed[1]!r}"
            )
        lines += [f"  event {e}" for e in again.event_differences]
    if again.incomplete:
        lines.append(f"  note: {again.incomplete}")
    return lines


def _event_lines(events: list[dict]) -> list[str]:
    lines = [f"events ({len(events)}):"]
    for e in events:
        robots = f" [{', '.join(e['robots'])}]" if e.get("robots") else ""
        lines.append(f"  t = {e['t']:8.3f} s  tick {e['tick']:<6} {e['level']:<7} {e['kind']}: {e['reason']}{robots}")
    return lines

"""Options shared by the commands, and loading a fleet file with them."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

import click

from fleetctl.config import Fleet, load_fleet_with_source


def _default_fleet() -> str:
    """config/sim8.yaml in the current folder, else the one beside this package's source."""
    here = Path("config/sim8.yaml")
    return str(here if here.exists() else Path(__file__).resolve().parents[3] / "config" / "sim8.yaml")


fleet_option = click.option(
    "--fleet", "fleet_path", default=_default_fleet, show_default="config/sim8.yaml",
    type=click.Path(dir_okay=False), help="Fleet file (YAML).",
)
limits_option = click.option(
    "--limits", nargs=2, type=click.FloatRange(min=0, min_open=True), default=None, metavar="V_MAX W_MAX",
    help="Override every robot's limits: m/s and rad/s (> 0).",
)
duration_option = click.option(
    "--duration", type=click.FloatRange(min=0, min_open=True), default=None,
    help="Seconds (default: the fleet's duration_s).",
)


def load(path: str, limits: tuple[float, float] | None) -> tuple[Fleet, str]:
    """The fleet file (and its text), with ``--limits`` applied."""
    from fleetctl.session.run import with_limits

    fleet, text = load_fleet_with_source(path)
    return (with_limits(fleet, *limits) if limits else fleet), text


def fixed_rate_only(fleet: Fleet, what: str) -> None:
    """Refuse ``pacing: frames`` where ticks keep a fixed grid: distributed agents tick in
    lock-step or on a shared wall-clock schedule, every one at the fleet's rate_hz."""
    if fleet.pacing == "frames":
        raise click.UsageError(f"{what} ticks at a fixed rate (agents share one tick grid); pacing: frames "
                               "is for central runs: set pacing: fixed (and rate_hz) in the fleet file")


DEFAULT_HOST = "127.0.0.1"


def default_path(directory: str | Path = "logs") -> Path:
    """``logs/<UTC timestamp>.mcap``."""
    return Path(directory) / f"{datetime.now(UTC).strftime('%Y-%m-%dT%H-%M-%S')}.mcap"


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` → (host, port); the host defaults to loopback.

    :raises ValueError: not a port number in 0–65535 (0: any free port).
    """
    host, sep, port = text.rpartition(":")
    host = host.strip("[]") if sep else DEFAULT_HOST
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"expected [HOST:]PORT, e.g. 8765 or 0.0.0.0:8765, not {text!r}") from None
    if not 0 <= number <= 65535:
        raise ValueError(f"port {number} is not in 0–65535")
    return host or DEFAULT_HOST, number

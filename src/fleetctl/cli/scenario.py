"""``fleetctl scenario``: write a fleet file of any size (ring or grid layout)."""

from __future__ import annotations

from pathlib import Path

import click

from fleetctl.config.loading import parse_fleet
from fleetctl.config.scenarios import KINDS, scenario_text


@click.command()
@click.argument("kind", type=click.Choice(KINDS))
@click.option("--robots", "-n", "n", type=click.IntRange(min=4), required=True, help="Number of robots.")
@click.option("--output", "-o", type=click.Path(dir_okay=False, writable=True), default=None,
              help="Fleet file to write (default: standard output).")
@click.option("--rate", "rate_hz", type=click.FloatRange(min=0, min_open=True), default=100.0, show_default=True,
              help="Control rate, Hz.")
@click.option("--spacing", type=click.FloatRange(min=0.4, min_open=True), default=0.5, show_default=True,
              help="Lattice spacing of the start poses, m.")
def scenario(kind: str, n: int, output: str | None, rate_hz: float, spacing: float) -> None:
    """Write a fleet file of N robots: leaders on a ring (or a grid's border), followers
    inside on a lattice, a connected graph and start poses at least SPACING apart.
    `fleetctl check` and `fleetctl run --dry-run` accept it as written."""
    try:
        text = scenario_text(kind, n, rate_hz, spacing)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--robots") from exc
    parse_fleet(text, output or "<scenario>")  # never write a file `check` would reject
    if output is None:
        click.echo(text, nl=False)
    else:
        Path(output).write_text(text, encoding="utf-8")
        click.echo(f"wrote {output}: {kind}, {n} robots", err=True)

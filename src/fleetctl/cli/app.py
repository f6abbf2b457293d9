"""The ``fleetctl`` command group: one-line failures, logging, and its commands."""

from __future__ import annotations

import logging
import sys

import click
import structlog

from fleetctl import __version__
from fleetctl.cli.check import check
from fleetctl.cli.replay import replay
from fleetctl.cli.run import run
from fleetctl.errors import ConfigError
from fleetctl.reasons import EXIT_CONFIG, EXIT_ERROR, EXIT_REFUSED
from fleetctl.session.preflight import PreflightRefused
from fleetctl.session.run import RunAborted


def _configure_logging(json_logs: bool, verbose: bool) -> None:
    renderer = structlog.processors.JSONRenderer() if json_logs else structlog.dev.ConsoleRenderer(colors=False)
    structlog.configure(
        processors=[structlog.processors.add_log_level, structlog.processors.TimeStamper(fmt="iso"), renderer],
        wrapper_class=structlog.make_filtering_bound_logger(logging.DEBUG if verbose else logging.WARNING),
        logger_factory=structlog.PrintLoggerFactory(sys.stderr),
    )


class _Cli(click.Group):
    """Fails in one line: a FleetError prints its type and message, no traceback."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except ConfigError as exc:
            for problem in exc.problems:
                click.echo(f"error: {problem}", err=True)
            ctx.exit(EXIT_CONFIG)
        except PreflightRefused as exc:
            click.echo(str(exc.verdict), err=True)
            click.echo("refused: fix the fleet or the robots' start, or run with --force", err=True)
            ctx.exit(EXIT_REFUSED)
        except RunAborted as exc:
            click.echo(f"error: {exc}", err=True)
            ctx.exit(exc.ending.end.exit_status or EXIT_ERROR)
        except (click.exceptions.Exit, click.ClickException, click.Abort):
            raise
        except Exception as exc:  # FleetError and the unexpected alike: one line, unless --debug
            if ctx.obj and ctx.obj.get("debug"):
                raise
            click.echo(f"error: {type(exc).__name__}: {exc}", err=True)
            ctx.exit(EXIT_ERROR)


@click.group(cls=_Cli)
@click.version_option(__version__, prog_name="fleetctl")
@click.option("--debug", is_flag=True, help="Show tracebacks.")
@click.option("--verbose", "-v", is_flag=True, help="Log events as they happen.")
@click.option("--log-json", is_flag=True, help="Log as JSON lines.")
@click.pass_context
def main(ctx: click.Context, debug: bool, verbose: bool, log_json: bool) -> None:
    """Run a decentralized containment law on a fleet of differential-drive robots."""
    ctx.obj = {"debug": debug}
    _configure_logging(log_json, verbose)


from fleetctl.cli.agents import COMMANDS as AGENT_COMMANDS  # noqa: E402
from fleetctl.cli.scenario import scenario  # noqa: E402

for _command in (check, run, replay, scenario):
    main.add_command(_command)
for _command in AGENT_COMMANDS:
    main.add_command(_command)
main.add_command(__import__("fleetctl.cli.probe", fromlist=["probe"]).probe)

"""The running session: the adapter interfaces, the clock, the loop, the safety gate,
the preflight and :func:`run`, which puts them together."""

from fleetctl.session.run import RunAborted, RunResult, run, run_fleet, with_limits

__all__ = ["RunAborted", "RunResult", "run", "run_fleet", "with_limits"]

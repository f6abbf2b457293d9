"""The running session: opening the adapters, the loop, the safety gate, the preflight and
:func:`run`, which puts them together (the adapter interfaces and the clocks are the base
layer's: :mod:`fleetctl.interfaces`, :mod:`fleetctl.clock`)."""

from fleetctl.session.run import RunAborted, RunResult, run, run_fleet, with_limits

__all__ = ["RunAborted", "RunResult", "run", "run_fleet", "with_limits"]

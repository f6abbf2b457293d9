"""The ``fleetctl`` command line.

Exit status (:mod:`fleetctl.reasons`): 0 success (every claim holds), 1 a runtime error,
2 a bad fleet file or usage, 3 the run finished but a claim of the verdict failed, 4 the
preflight refused the run (or ``check --simulate`` found it unsafe), 5 the safety layer
ended the run (a ``stop_all`` policy or an ``all`` e-stop), 130 stopped by the operator.

:func:`entry` is the console script. It takes Ctrl-C and SIGTERM from its first line,
before the heavy imports: until a run installs its own handlers (which stop every robot),
no robot is connected, so the command ends at once with 130 and one line.
"""

from __future__ import annotations

import os
import signal
import sys
from typing import Any

EXIT_INTERRUPTED = 130


def _stopped_early(signum: int, _frame: Any) -> None:
    # No robot is connected outside a run (a run takes the signals itself), so end now: an
    # exception could be swallowed by whatever module is loading.
    print(f"stopped by the operator ({signal.Signals(signum).name}); no robot was being commanded",
          file=sys.stderr, flush=True)
    os._exit(EXIT_INTERRUPTED)


def entry() -> None:
    """``fleetctl`` and ``python -m fleetctl``."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _stopped_early)
    from fleetctl.cli.app import main

    main(prog_name="fleetctl")


def __getattr__(name: str) -> Any:
    if name == "main":  # the click group, loaded only when asked for (tests, scripts)
        from fleetctl.cli.app import main

        return main
    raise AttributeError(name)

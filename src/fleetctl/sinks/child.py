"""The entry of the writer process (:mod:`fleetctl.sinks.writer`):

    python -m fleetctl.sinks.child <in fd> <out fd>

Its priority is lowered before anything is imported: its start-up (a fresh interpreter
and about a second of imports) then takes no CPU that the loop, or in a distributed run
the robots' agents starting at the same instant, need.
"""

import os
import sys

#: The writer's niceness: below the loop, so that the loop, woken at its deadline, takes the
#: core at once (at equal priority the scheduler may first let a running writer finish its
#: slice, about a millisecond); the queue absorbs the writer's waits.
CHILD_NICE = 10

if __name__ == "__main__":
    os.nice(CHILD_NICE)
    from multiprocessing.connection import Connection

    from fleetctl.sinks.writer import serve

    serve(Connection(int(sys.argv[1]), writable=False), Connection(int(sys.argv[2]), readable=False))

"""python -m fleetctl: the command line."""

from fleetctl.cli import entry

entry()

"""python -m fleetctl: the command line."""

from fleetctl.cli import main

main()

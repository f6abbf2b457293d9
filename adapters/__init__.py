"""Adapter implementations of fleetctl's PoseSource and RobotLink interfaces.

Each folder is one adapter, registered by an entry point in pyproject.toml.
Adapters import only what `fleetctl` exports publicly.
"""

"""The fleet file: its models and its loading (YAML, validated, errors with file, line and key)."""

from fleetctl.config.loading import load_fleet, load_fleet_with_source, parse_fleet
from fleetctl.config.models import (
    Adapter,
    Avoidance,
    Fleet,
    Geofence,
    Limits,
    Robot,
    Safety,
    Telemetry,
)

__all__ = [
    "Adapter",
    "Avoidance",
    "Fleet",
    "Geofence",
    "Limits",
    "Robot",
    "Safety",
    "Telemetry",
    "load_fleet",
    "load_fleet_with_source",
    "parse_fleet",
]

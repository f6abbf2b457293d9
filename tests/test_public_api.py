"""The public surface stays small and honest; the core never imports an adapter."""

import subprocess
import sys

import fleetctl


def test_all_is_sorted_and_exported():
    assert list(fleetctl.__all__) == sorted(fleetctl.__all__)
    for name in fleetctl.__all__:
        assert hasattr(fleetctl, name), name


def test_core_imports_no_adapter():
    code = (
        "import sys, fleetctl, fleetctl.cli, fleetctl.session.run, fleetctl.session.loop, fleetctl.control.law, fleetctl.sinks.recorder,"
        " fleetctl.audit.recording, fleetctl.session.preflight, fleetctl.sinks.telemetry, fleetctl.control.analysis, fleetctl.session.gate;"
        "print([m for m in sys.modules if m.startswith('fleetctl_adapters') or m.startswith('tools')])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_adapters_import_only_the_public_core():
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "adapters"
    for path in root.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("fleetctl."):
                raise AssertionError(f"{path}: imports {node.module}; adapters use only `fleetctl`")


def test_adapters_are_found_by_entry_point_and_unknown_names_list_the_known():
    import pytest

    from fleetctl.errors import AdapterNotFound
    from fleetctl.registry import (
        POSE_SOURCE_GROUP,
        ROBOT_LINK_GROUP,
        available,
        load_adapter,
    )

    assert {"sim", "natnet"} <= set(available(POSE_SOURCE_GROUP))
    assert {"sim", "aria"} <= set(available(ROBOT_LINK_GROUP))
    assert load_adapter(POSE_SOURCE_GROUP, "sim").__name__ == "SimPoseSource"
    with pytest.raises(AdapterNotFound, match="known: .*sim"):
        load_adapter(ROBOT_LINK_GROUP, "carrier-pigeon")


def test_a_link_with_nothing_special_describes_itself_so():
    """RobotLinkBase's describe(): no rate, resolution or motion, so a simulation leaves
    its robot ideal; the interface requires describe() of every link."""
    from fleetctl import LinkDescription, RobotLink, RobotLinkBase

    class Plain(RobotLinkBase):
        def _send(self, v, w):
            pass

    said = Plain("R1").describe()
    assert said == LinkDescription() and not said.changes_commands
    assert isinstance(Plain("R1"), RobotLink)
    assert not isinstance(type("NoDescribe", (), {"robot_id": "R1", "capabilities": frozenset(),
                                                  **{m: lambda self: None for m in
                                                     ("connect", "send", "stop", "estop", "status", "close")}})(),
                          RobotLink)

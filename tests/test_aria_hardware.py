"""Against a real AmigoBot, only when asked: ``FLEETCTL_ARIA_URL=/dev/ttyUSB0`` (or
``socket://<bridge>:8101``) runs these; otherwise they are skipped. They never move
the robot: connect, read its status, command zero, close."""

from __future__ import annotations

import os

import pytest
from fleetctl_adapters.aria import AriaRobotLink

from tests.aria_helpers import Robot, context, wait_until

URL = os.environ.get("FLEETCTL_ARIA_URL")
pytestmark = pytest.mark.skipif(not URL, reason="set FLEETCTL_ARIA_URL to a real AmigoBot's link")


def test_real_robot_connects_reports_and_closes():
    lk = AriaRobotLink(Robot("hw", URL), {"baud": int(os.environ.get("FLEETCTL_ARIA_BAUD", "9600"))}, context())
    try:
        lk.connect()
        st = lk.status()
        assert st.connected and st.odometry is not None, st.detail
        assert wait_until(lambda: lk.counters.sips >= 10, 3.0)  # SIPs every 100 ms
        assert 9.0 < lk.status().battery_v < 16.0
        lk.stop()
    finally:
        lk.close()
    assert not lk.status().connected

"""A recording survives its process: SIGKILL of the run lets its writer close the file,
SIGKILL of both loses at most the last second, Ctrl-C and SIGTERM close the file with its
summary. Real-time dry runs in a subprocess; the test and
the run share the host's monotonic clock, so the loss is measured against the kill time."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import CEILING_S, wait_until
from mcap.reader import make_reader

from fleetctl.sinks.reading import read_recording
from fleetctl.cli import main
from fleetctl.errors import FleetError

ROOT = Path(__file__).resolve().parents[1]
FLEETCTL = str(Path(sys.executable).with_name("fleetctl"))


def _start(path: Path) -> subprocess.Popen:
    cmd = [FLEETCTL, "run", "--dry-run", "--realtime", "--limits", "0.5", "2.0", "--duration", "30", "--record", str(path)]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _recorded_until(path: Path, seconds: float, proc: subprocess.Popen) -> None:
    """Wait until the file holds ``seconds`` of ticks in complete chunks (bounded)."""

    def recorded() -> bool:
        assert proc.poll() is None, proc.communicate(timeout=5)
        try:
            rec = read_recording(path)
        except (FileNotFoundError, FleetError):
            return False  # not started, or no whole chunk yet
        return rec.states[rec.ticks[-1]]["t"] >= seconds

    if not wait_until(recorded, step=0.1):
        proc.kill()
        proc.communicate(timeout=10)
        pytest.fail(f"no {seconds} s of recording within {CEILING_S:g} s")


def _kill_at(path: Path, proc: subprocess.Popen, seconds: float, writer_too: bool) -> int:
    """SIGKILL the run (and its writer process) once ``seconds`` are recorded: the kill time."""
    try:
        _recorded_until(path, seconds, proc)
        writer = int(read_recording(path).metadata["fleetctl"]["writer_pid"])
        killed_ns = time.monotonic_ns()
        proc.send_signal(signal.SIGKILL)
        if writer_too:
            os.kill(writer, signal.SIGKILL)
    finally:
        proc.kill()
        proc.communicate(timeout=10)
    return killed_ns


def _lost_s(rec, killed_ns: int) -> float:
    assert rec.ticks == list(range(len(rec.ticks)))  # every tick up to the break, none skipped
    return (killed_ns - rec.timing[rec.ticks[-1]]["now_ns"]) * 1e-9


def test_sigkill_of_the_run_and_its_writer_leaves_a_file_replay_reads_up_to_the_last_second(tmp_path):
    path = tmp_path / "killed.mcap"
    killed_ns = _kill_at(path, _start(path), 3.0, writer_too=True)
    rec = read_recording(path)
    assert not rec.complete and rec.truncation
    assert 0.0 <= _lost_s(rec, killed_ns) <= 1.0
    assert "fleet.resolved.json" in rec.attachments and rec.events[0]["kind"] == "start"
    out = CliRunner().invoke(main, ["replay", str(path)])
    assert out.exit_code in (0, 3, 6), out.output  # 6: replay's status for a cut file
    assert "TRUNCATED" in out.output and f"ticks: {len(rec.ticks)} (0–{rec.ticks[-1]})" in out.output


def test_sigkill_of_the_run_alone_lets_its_writer_close_the_file(tmp_path):
    """The writer process reads what the run handed over, to the end of the pipe, and
    closes the file with its summary."""
    path = tmp_path / "run-killed.mcap"
    killed_ns = _kill_at(path, _start(path), 2.0, writer_too=False)
    assert wait_until(lambda: read_recording(path).complete, step=0.1), "the writer never closed the file"
    rec = read_recording(path)
    assert rec.complete and rec.truncation is None
    assert 0.0 <= _lost_s(rec, killed_ns) <= 0.5
    assert rec.metadata["recording"]["stop_reason"] == "the run's process ended without a stop"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_an_operator_stop_closes_the_file_with_its_summary(tmp_path, sig):
    path = tmp_path / "stopped.mcap"
    proc = _start(path)
    try:
        _recorded_until(path, 1.5, proc)
        proc.send_signal(sig)
        proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
        _, stderr = proc.communicate(timeout=10)
    assert proc.returncode == 130, stderr.decode()[-2000:]
    rec = read_recording(path)
    assert rec.complete and rec.truncation is None
    assert rec.events[-1]["kind"] == "stop" and rec.events[-1]["reason"] == f"operator: {sig.name}"
    assert rec.events[-1]["cause"] == "operator"
    assert rec.metadata["recording"]["stop_reason"] == f"operator: {sig.name}"
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.chunk_indexes
    assert summary.statistics.message_count == sum(rec.counts.values())
    assert os.path.getsize(path) == rec.size_bytes

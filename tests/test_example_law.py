"""examples/virtual_structure (docs/laws.md): a lab's own law from outside the repository,
installed from its folder into a folder of this test's environment, runs ``fleetctl run
--dry-run`` and ``--agents`` with its own law, its claim is the verdict's, and its
recording recomputes bit for bit."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest
from conftest import ROOT

EXAMPLE = ROOT / "examples" / "virtual_structure"


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """PYTHONPATH for a fleetctl that finds the example's law by its entry point."""
    tmp = tmp_path_factory.mktemp("example")
    source, site = tmp / "source", tmp / "site"
    shutil.copytree(EXAMPLE, source)  # the build's own files stay out of the work tree
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index",
                    "--target", str(site), str(source)], check=True)
    return str(site)


def _fleetctl(fleetctl, site, *args):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [site, os.environ.get("PYTHONPATH")]))}
    return fleetctl(*args, "--fleet", EXAMPLE / "fleet.yaml", env=env).finish()


def test_without_the_package_the_law_is_unknown(fleetctl):
    code, out = fleetctl("check", "--fleet", EXAMPLE / "fleet.yaml").finish()
    assert code != 0 and "law.kind: no law 'virtual_structure' in fleetctl.laws" in out


def test_the_example_runs_dry_with_its_own_claim_and_recomputes(fleetctl, installed, tmp_path):
    record = tmp_path / "square4.mcap"
    code, out = _fleetctl(fleetctl, installed, "run", "--dry-run", "--record", record)
    assert code == 0, out
    assert "[ok] slots: every slot error" in out and "[ok] safety" in out and "[ok] bounded controls" in out
    env = {**os.environ, "PYTHONPATH": installed}
    code, out = fleetctl("replay", "--recompute", record, env=env).finish()
    assert code == 0, out
    assert "[ok] slots" in out and "identical to the recorded ones, bit for bit" in out


def test_the_example_runs_as_agents(fleetctl, installed):
    code, out = _fleetctl(fleetctl, installed, "run", "--dry-run", "--agents", "--duration", "16", "--no-record")
    assert code == 0, out
    assert "4 agents" in out and "[ok] slots: every slot error" in out and "verdict: every claim holds" in out

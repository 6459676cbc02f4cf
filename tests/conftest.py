"""Shared test setup.

rerun-sdk writes analytics/config files under the XDG folders: point them at a throwaway
directory before any test imports rerun, so the test run never touches the home folder.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import tempfile

import pytest

_XDG_ROOT = tempfile.mkdtemp(prefix="cpsgraph-tests-xdg-")
for _name in ("XDG_DATA_HOME", "XDG_CONFIG_HOME", "XDG_CACHE_HOME"):
    os.environ[_name] = os.path.join(_XDG_ROOT, _name.lower())
    os.makedirs(os.environ[_name], exist_ok=True)
os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")
_RAY_HOME = tempfile.mkdtemp(prefix="cpsg-ray-home-", dir="/tmp")  # one per test process (see private_ray)


@pytest.fixture
def private_ray(tmp_path, monkeypatch):  # noqa: ANN001, ANN201 (pytest's fixtures)
    """A test that starts its own local Ray: one throwaway home folder per test process, session files in a
    throwaway folder (a short path: Ray's sockets), and one such test at a time on the machine (a file lock
    across xdist workers).

    Measured (session 5): a Ray test with the real home folder beside one with a throwaway home, in two
    xdist workers at once, failed with Ray's "InvalidAuthToken"; the two in one process after each other,
    each with its own home folder, the second cluster never started (a GCS port-file time-out); with one
    home folder per process both pass."""
    pytest.importorskip("ray")
    monkeypatch.setenv("HOME", _RAY_HOME)
    ray_temp = tempfile.mkdtemp(prefix="cpsg-ray-", dir="/tmp")
    monkeypatch.setenv("CPSGRAPH_RAY_TEMP_DIR", ray_temp)
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    with open(os.path.join(tempfile.gettempdir(), "cpsgraph-tests-ray.lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield ray_temp
        finally:
            shutil.rmtree(ray_temp, ignore_errors=True)

"""Shared test setup.

rerun-sdk writes analytics/config files under the XDG folders: point them at a throwaway
directory before any test imports rerun, so the test run never touches the home folder.
"""

from __future__ import annotations

import os
import tempfile

_XDG_ROOT = tempfile.mkdtemp(prefix="cpsgraph-tests-xdg-")
for _name in ("XDG_DATA_HOME", "XDG_CONFIG_HOME", "XDG_CACHE_HOME"):
    os.environ[_name] = os.path.join(_XDG_ROOT, _name.lower())
    os.makedirs(os.environ[_name], exist_ok=True)
os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")

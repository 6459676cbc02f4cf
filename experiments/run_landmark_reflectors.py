"""Thin entry to the landmark-reflector study (the logic lives in :mod:`cpsgraph.studies.landmark_reflectors`).

    .venv/bin/python experiments/run_landmark_reflectors.py [--seeds 20] [--out experiments/landmark_reflectors.md]

is ``python -m cpsgraph.studies.landmark_reflectors`` with this folder's configs and table as defaults.
"""

from __future__ import annotations

import sys
from pathlib import Path

from cpsgraph.studies.landmark_reflectors import main

HERE = Path(__file__).resolve().parent

if __name__ == "__main__":
    defaults = ["--experiments-dir", str(HERE), "--out", str(HERE / "landmark_reflectors.md")]
    raise SystemExit(main(defaults + sys.argv[1:]))

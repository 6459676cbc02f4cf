"""The tests' default levels, in a module of their own: the plain solve's signatures
(:mod:`cpsgraph.estimation.adjusted`) name them without loading the quality control and SciPy
(tests/test_solve_imports.py)."""

from __future__ import annotations

DEFAULT_ALPHA = 0.05  # global test
DEFAULT_ALPHA_W = 0.001  # per-component w-test (Baarda's B-method value: critical |w| 3.29)
DEFAULT_PROBABILITY = 0.95  # relative precision: the ellipses' probability

"""cpsgraph: factor-graph backend for the Cooperative Positioning System."""
__version__ = "0.1.0"

"""Example sweep files shipped with cablegrad (docs/sweeps.md)."""

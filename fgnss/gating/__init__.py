"""NLOS gating: obstacles into the skyplot, per-satellite labels, exclusion policies."""

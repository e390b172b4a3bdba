"""Input/output: truth files, result writers (no processing)."""

"""GNSS core: time, frames, RINEX, broadcast ephemerides, corrections, weighting, epoch solvers."""

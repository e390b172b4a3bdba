"""The drive graph's inputs (no I/O): per epoch the pseudoranges in the factors' terms (the
numpy measurement model evaluated at the WLS fix, under the gate's weights), the WLS first
guesses, the Doppler velocity and the stop detector's verdict."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fgnss.config import Config, GnssConfig
from fgnss.gnss.constants import CLIGHT_MPS
from fgnss.gnss.epoch_solvers import EpochSolutions, ref_fixes
from fgnss.gnss.model import EpochSolverOptions, Evaluation, evaluate
from fgnss.gnss.observables import EpochBatch
from fgnss.gnss.tdcp import PairResult, PhaseEpoch, drive_tdcp
from fgnss.gnss.velocity import DopplerVelocity, doppler_velocity
from fgnss.gnss.weighting import ObsWeights
from fgnss.graph.builder import EpochInput
from fgnss.graph.factors import EpochMeasurements, RelativePose
from fgnss.graph.guards import StopDetector

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def epoch_measurements(
    batch: EpochBatch,
    gnss: GnssConfig,
    opts: EpochSolverOptions,
    x_m: FloatArray,
    e: int,
    weights: ObsWeights | None = None,
) -> EpochMeasurements | None:
    """Epoch `e`'s pseudorange factors' inputs, with the elevation mask, weights and
    iono/tropo delays of the numpy model evaluated at `x_m` = (x, y, z, clocks...) in m."""
    if not np.all(np.isfinite(x_m[:3])):
        return None
    x = np.nan_to_num(np.asarray(x_m, dtype=float))[None]
    ev = evaluate(batch, np.array([e]), x, gnss, opts, weights)
    return measurements_from(batch, ev, 0, e, x[0])


def measurements_from(
    batch: EpochBatch, ev: Evaluation, j: int, e: int, x_eval_m: FloatArray
) -> EpochMeasurements | None:
    """Row j of an evaluation (batch epoch e, evaluated at `x_eval_m`) as factor inputs:
    the used pseudoranges, their Doppler, and where the model was evaluated."""
    s = np.flatnonzero(ev.used[j])
    if not s.size:
        return None
    # residual v = pr_corr - (rho + clk + I + T) -> pr_corr - I - T = v + rho + clk
    return EpochMeasurements(
        batch.pr_corr_m[e, s] - ev.iono_m[j, s] - ev.tropo_m[j, s],
        batch.x_sv_ecef_m[e, s],
        batch.clock_col[e, s],
        np.sqrt(ev.var_m2[j, s]),
        s,
        batch.doppler_hz[e, s],
        CLIGHT_MPS / batch.freq_hz[e, s],
        batch.v_sv_ecef_mps[e, s],
        np.asarray(x_eval_m[:3], dtype=float).copy(),
    )


@dataclass
class DriveInputs:
    """A prepared drive for the graph modes: per-epoch inputs and robust masks (batch rows;
    a mask marks the pseudoranges the kernel wraps, None: all)."""

    epochs: list[EpochInput]
    robust_masks: list[BoolArray | None]
    ref: EpochSolutions
    tdcp: list[PairResult] | None = None  # graph.tdcp: each epoch's pair from the last
    last_phase: PhaseEpoch | None = None  # the batch's last epoch (the next one's previous)
    static: bool = False  # a static drive (is_static): every epoch stationary


def drive_inputs(
    batch: EpochBatch,
    cfg: Config,
    opts: EpochSolverOptions,
    ref: EpochSolutions,
    weights: ObsWeights | None = None,
    yaw_rad: FloatArray | None = None,
    last_fix_m: FloatArray | None = None,
    odometry: list[RelativePose | None] | None = None,
    prev_phase: PhaseEpoch | None = None,
    causal: bool = False,
) -> DriveInputs:
    """Measurements of every epoch under the gate's `weights`, evaluated at the WLS fix
    `ref` (or, without one, at the last fix: the elevation mask and delays hardly move over
    an outage; `last_fix_m` = (x, y, z, clocks) in m is the last fix before this batch, for
    live epoch-by-epoch use). The robust kernel wraps every pseudorange under
    `graph.robust_all`, else only those the weights mark (`gating.policy: robust`). With
    `graph.tdcp`, each epoch's carrier-phase displacement from the one before (`prev_phase`:
    the epoch before the batch) at the same reference positions. `causal` (the online
    modes): a stop from the epoch the detector declares it, as live has it, not from the
    slow run's start."""
    t0 = int(batch.t_ns[0])
    ok = ref_fixes(ref)
    # the model is evaluated at each epoch's WLS fix, or the last one before it
    last = np.where(ok, np.arange(batch.n_epochs), -1)
    last = np.maximum.accumulate(last)
    fixes = np.concatenate([ref.x_ecef_m, np.nan_to_num(ref.clock_m)], axis=1)
    if last_fix_m is not None:  # row -1: the fix before the batch
        fixes = np.vstack([fixes, last_fix_m[None]])
    have = (last >= (-1 if last_fix_m is not None else 0)) & np.array(
        [not s for s in batch.epoch_status]
    )
    idx = np.flatnonzero(have)
    x_eval = fixes[last[idx]]
    ev = evaluate(batch, idx, x_eval, cfg.gnss, opts, weights)
    marked = None if weights is None else weights.robust
    meas_of: dict[int, EpochMeasurements] = {}
    for j, e in enumerate(idx.tolist()):
        m = measurements_from(batch, ev, j, e, x_eval[j])
        if m is not None:
            meas_of[e] = m
    vel = doppler_velocity(batch, ref.x_ecef_m, ok)
    stationary = stationary_epochs(batch, ref, cfg, vel, causal)
    tdcp = None
    if cfg.graph.tdcp:
        x_ref = np.full((batch.n_epochs, 3), np.nan)
        x_ref[idx] = x_eval[:, :3]
        tdcp = drive_tdcp(batch, x_ref, ok, cfg.gnss, cfg.tdcp, prev_phase, weights)
    out: list[EpochInput] = []
    masks: list[BoolArray | None] = []
    for e in range(batch.n_epochs):
        meas = meas_of.get(e)
        yaw = None if yaw_rad is None or not np.isfinite(yaw_rad[e]) else float(yaw_rad[e])
        out.append(
            EpochInput(
                (int(batch.t_ns[e]) - t0) * 1e-9,
                meas,
                ref.x_ecef_m[e].copy() if ok[e] else None,
                ref.clock_m[e].copy() if ok[e] else None,
                bool(stationary[e]),
                yaw,
                vel.v_ecef_mps[e].copy() if np.all(np.isfinite(vel.v_ecef_mps[e])) else None,
                None if odometry is None else odometry[e],
                None if tdcp is None else tdcp.pairs[e].disp,
            )
        )
        mask = None  # None: the kernel on all
        if meas is not None and not cfg.graph.robust_all:
            mask = np.zeros(len(meas.pr_m), bool) if marked is None else marked[e, meas.slots]
        masks.append(mask)
    static = is_static(ref, cfg)
    if tdcp is None:
        return DriveInputs(out, masks, ref, static=static)
    return DriveInputs(out, masks, ref, tdcp.pairs, tdcp.last, static)


def stationary_epochs(
    batch: EpochBatch,
    ref: EpochSolutions,
    cfg: Config,
    vel: DopplerVelocity | None = None,
    causal: bool = False,
) -> BoolArray:
    """Per epoch, whether the receiver stands still: every epoch of a static drive
    (`is_static`), else the epochs of every slow run `StopDetector` declares a stop, from the
    run's start (a car at a light or a stop; `causal`: from the epoch it is declared)."""
    n = batch.n_epochs
    if is_static(ref, cfg):
        return np.ones(n, bool)
    if not cfg.graph.stationary_detection:
        return np.zeros(n, bool)
    if vel is None:
        vel = doppler_velocity(batch, ref.x_ecef_m, ref_fixes(ref))
    speed = np.where(vel.n_used >= 5, np.linalg.norm(vel.v_ecef_mps, axis=1), np.nan)
    t_s = (batch.t_ns - batch.t_ns[0]) * 1e-9
    det = StopDetector(cfg.graph.stationary_speed_mps, cfg.graph.stationary_min_s)
    out = np.zeros(n, bool)
    for e in range(n):
        if det.update(e, float(t_s[e]), float(speed[e])) and det.run_start is not None:
            out[e if causal else det.run_start : e + 1] = True
    return out


def is_static(ref: EpochSolutions, cfg: Config) -> bool:
    """`graph.motion`, with `auto` deciding from the spread of the WLS fixes."""
    if cfg.graph.motion != "auto":
        return cfg.graph.motion == "static"
    x = ref.x_ecef_m[ref_fixes(ref)]
    if len(x) < 10:
        return False
    d = np.linalg.norm(x - np.median(x, axis=0), axis=1)
    return bool(np.percentile(d, 68) < cfg.graph.static_spread_m)

"""Online positioning one epoch at a time: `LivePositioner` (no I/O) is the Python API a ROS
node or any live source drives; `run_live` feeds it from a source and writes each fix as it
comes (what `fgnss live` runs on a replayed file or a TCP UBX stream).

Each `step()` takes one epoch of observations (and, for the gated methods, that epoch's
LiDAR obstacles and INS yaw) and returns its causal fix from the same stages the batch
pipeline uses: signal selection and satellite states, the WLS fix that linearises the
graph, the NLOS gate, and the online engine (iSAM2 or fixed-lag)."""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from fgnss.config import Config
from fgnss.errors import ConfigError, FgnssError
from fgnss.gating.detectors import detector_of
from fgnss.gating.gate import EpochObstacles, NlosMemory, gate_drive
from fgnss.gnss.ephemeris_types import NavData
from fgnss.gnss.epoch_solvers import ref_fixes, solve_epochs
from fgnss.gnss.frames import ecef_to_geodetic
from fgnss.gnss.obsdata import ObsData
from fgnss.gnss.observables import prepare_epochs
from fgnss.gnss.tdcp import PhaseEpoch
from fgnss.gnss.time import week_tow
from fgnss.graph.factors import RelativePose
from fgnss.graph.guards import StopDetector, YawGuard
from fgnss.graph.inputs import drive_inputs
from fgnss.graph.smoothers import OnlineEngine
from fgnss.lidar.odometry import OK, OdometryEpoch
from fgnss.sources.drive import Frame
from fgnss.status import flag_fixes

if TYPE_CHECKING:
    from fgnss.stages.odometry import CausalOdometry

FloatArray = npt.NDArray[np.float64]

ONLINE_MODES = {"isam2": "isam2", "fixed-lag": "fixed-lag"}
log = logging.getLogger(__name__)


@dataclass
class LiveFix:
    """One epoch's causal fix (NaN position when there is none yet)."""

    t_ns: int
    x_ecef_m: FloatArray
    llh: FloatArray  # lat_deg, lon_deg, h_m
    status: str
    n_sat: int
    latency_s: float


class LivePositioner:
    """Online positioning, one epoch per `step()`; `mode` is `isam2` or `fixed-lag`."""

    def __init__(self, cfg: Config, mode: str = "isam2") -> None:
        from fgnss.methods import REFERENCE, epoch_options

        if mode not in ONLINE_MODES:
            raise ConfigError(f"unknown online mode {mode!r}: {' | '.join(ONLINE_MODES)}")
        self.cfg, self.mode = cfg, ONLINE_MODES[mode]
        self.opts = epoch_options(REFERENCE, cfg)
        self.engine: OnlineEngine | None = None
        self.t0_ns: int | None = None
        g = cfg.graph
        self.stops = StopDetector(g.stationary_speed_mps, g.stationary_min_s)
        self.n_seen = 0
        self.yaw_guard = YawGuard()  # the yaw convention, judged on the first fast epochs
        self.yaw_rejected = False
        self.yaw_seen = False  # a yaw came with an epoch (later ones without: ok_no_yaw)
        self.last_fix_m: FloatArray | None = None  # the last WLS fix: x, y, z, clocks (m)
        self.last_t_ns: int | None = None  # the last epoch taken (later ones only)
        self.last_phase: PhaseEpoch | None = None  # graph.tdcp: the last epoch's phases
        # the last epoch's Doppler velocity (ENU, m/s): seeds the map detectors' and the
        # odometry's registrations; and its attitude (nav <- body) for the odometry's check
        self.last_v_enu_mps: FloatArray | None = None
        self.last_r_nav_body: FloatArray | None = None
        self.odometry_counts: Counter[str] = Counter()  # graph.lidar_odometry: per status
        self.odometry: CausalOdometry | None = None  # graph.lidar_odometry with frames
        # the map detectors' held labels (one memory per stream, as batch has one per drive)
        self.nlos_memory = NlosMemory(cfg.gating.nlos_hold_s, cfg.gating.cn0_drop_db)

    def _stationary(self, t_ns: int, speed_mps: float) -> bool:
        """Causal stop detection (the batch modes' `StopDetector`, without their backfill of
        a stop's first seconds)."""
        g = self.cfg.graph
        if g.motion == "static":
            return True
        if not g.stationary_detection:
            return False
        self.n_seen += 1
        return self.stops.update(self.n_seen, t_ns * 1e-9, speed_mps)

    def step(
        self,
        obs: ObsData,
        nav: NavData,
        obstacles: EpochObstacles | None = None,
        odometry: OdometryEpoch | None = None,
        r_nav_body: FloatArray | None = None,
        frame: Frame | None = None,
    ) -> LiveFix:
        """The causal fix of the one epoch in `obs` (an epoch that cannot be used becomes a
        status, never an exception). With `obstacles`, its pseudoranges are gated per
        `gating.policy` and its yaw enters the heading factors. With `graph.lidar_odometry`,
        a relative-pose factor where the LiDAR motion since the last epoch agrees with the
        Doppler velocities: from the epoch's `frame` (its scans registered here, as the batch
        registers them: `CausalOdometry`), or a given `odometry` with the epoch's INS attitude
        `r_nav_body`."""
        t_start = time.perf_counter()
        t_ns = int(obs.epoch_time_ns[0])
        nan3 = np.full(3, np.nan)
        if self.last_t_ns is not None and t_ns <= self.last_t_ns:  # a repeated or late epoch
            return LiveFix(t_ns, nan3, nan3, "out_of_order", 0, 0.0)
        t_prev_ns, self.last_t_ns = self.last_t_ns, t_ns
        try:
            batch = prepare_epochs(obs, nav, self.cfg.gnss)
        except FgnssError:  # e.g. no ephemeris decoded yet on a fresh stream
            self._frame_odometry(frame, self.last_v_enu_mps, None)  # the chain goes on
            self.last_phase = self.last_v_enu_mps = None
            return LiveFix(t_ns, nan3, nan3, "no_ephemeris", 0, 0.0)
        ref = solve_epochs(batch, self.cfg.gnss, self.cfg.solver, self.opts)
        v_prev, r_prev = self.last_v_enu_mps, self.last_r_nav_body
        if detector_of(self.cfg).builds_map or self.cfg.graph.lidar_odometry:
            from fgnss.stages.odometry import epoch_velocities_enu

            v = epoch_velocities_enu(batch, ref)[0]
            self.last_v_enu_mps = v if np.all(np.isfinite(v)) else None
        self.last_r_nav_body = r_nav_body
        weights = yaw = None
        if obstacles is not None:
            weights = gate_drive(
                batch, ref, [obstacles], self.cfg, graph=True, memory=self.nlos_memory
            ).weights
            if self.cfg.graph.heading_factor and not self.yaw_rejected:
                yaw = np.array([obstacles.yaw_rad])
        inputs = drive_inputs(batch, self.cfg, self.opts, ref, weights, yaw, self.last_fix_m,
                              prev_phase=self.last_phase)  # fmt: skip
        self.last_phase = inputs.last_phase
        if ref_fixes(ref)[0]:
            self.last_fix_m = np.concatenate([ref.x_ecef_m[0], np.nan_to_num(ref.clock_m[0])])
        inp, mask = inputs.epochs[0], inputs.robust_masks[0]
        if frame is not None and odometry is None:
            inp.odometry = self._frame_odometry(frame, v_prev, self.last_v_enu_mps)
        elif odometry is not None and self.cfg.graph.lidar_odometry:
            dt = 0.0 if t_prev_ns is None else (t_ns - t_prev_ns) * 1e-9
            inp.odometry = self._odometry_factor(odometry, v_prev, r_prev, dt)
        if self.t0_ns is None:
            self.t0_ns = t_ns
        inp.t_s = (t_ns - self.t0_ns) * 1e-9
        speed = np.nan if inp.v0_ecef_mps is None else float(np.linalg.norm(inp.v0_ecef_mps))
        inp.stationary = self._stationary(t_ns, speed)
        if self.engine is None:
            static = self.cfg.graph.motion == "static"
            self.engine = OnlineEngine(self.cfg, len(batch.clock_systems), self.mode, static)
        n_sat = 0 if inp.meas is None else len(inp.meas.pr_m)
        try:
            fix = self.engine.step(inp, mask)
        except RuntimeError as err:  # GTSAM gave up on this update: restart the graph
            log.warning("epoch %d: online graph update failed (%s); graph restarted", t_ns, err)
            self.engine = None
            return LiveFix(t_ns, nan3, nan3, "graph_restarted", n_sat, 0.0)
        if fix is None:  # the graph waits for a WLS fix (to start, or after a gap): why not
            return LiveFix(t_ns, nan3, nan3, str(ref.status[0]), n_sat, 0.0)
        if obstacles is not None and yaw is not None:
            verdict = self.yaw_guard.update(fix.x_ecef_m, fix.v_ecef_mps, obstacles.yaw_rad)
            if verdict not in (None, "ok") and not self.yaw_rejected:
                log.warning(
                    "live: the INS yaw disagrees with the GNSS velocity (%s); heading factors "
                    "are left out from now on. Yaw must be ENU (counter-clockwise from East); "
                    "heading from north is 90 deg - yaw",
                    verdict,
                )
                self.yaw_rejected = True
        status = fix.status
        if obstacles is not None:  # the notes the batch pipeline puts on its fixes
            has_yaw = bool(np.isfinite(obstacles.yaw_rad))
            self.yaw_seen = self.yaw_seen or has_yaw
            no_yaw = self.yaw_seen and not has_yaw and self.cfg.graph.heading_factor
            status = str(
                flag_fixes(
                    [fix.status],
                    self.yaw_rejected,
                    np.array([no_yaw]),
                    np.array([not obstacles.available]),
                )[0]
            )
        llh = ecef_to_geodetic(fix.x_ecef_m[None])[0]
        return LiveFix(t_ns, fix.x_ecef_m, llh, status, n_sat, time.perf_counter() - t_start)

    def _frame_odometry(
        self, frame: Frame | None, v_prev: FloatArray | None, v_cur: FloatArray | None
    ) -> RelativePose | None:
        """`graph.lidar_odometry`: the frame's scans registered, the motion since the last
        epoch read and checked (`CausalOdometry.at_frame`), counted per status."""
        if frame is None or not self.cfg.graph.lidar_odometry:
            return None
        from fgnss.stages.odometry import CausalOdometry, relative_pose

        self.odometry = self.odometry or CausalOdometry(self.cfg)
        e = self.odometry.at_frame(frame, v_prev, v_cur)
        if e is not None:
            self.odometry_counts[e.status] += 1
        return relative_pose(e, self.cfg)

    def _odometry_factor(
        self,
        e: OdometryEpoch,
        v_prev: FloatArray | None,
        r_prev: FloatArray | None,
        dt_s: float,
    ) -> RelativePose | None:
        """The relative-pose input of an odometry given to `step`: checked against the
        Doppler velocities of both epochs as the frames' odometry is
        (`disagrees_with_doppler`)."""
        from fgnss.stages.odometry import DOPPLER_GAP, disagrees_with_doppler, relative_pose

        v_cur = self.last_v_enu_mps
        if (
            e.status == OK
            and dt_s > 0
            and v_prev is not None
            and v_cur is not None
            and r_prev is not None
            and disagrees_with_doppler(e, v_prev, v_cur, r_prev, dt_s, self.cfg)
        ):
            e.status = DOPPLER_GAP
        self.odometry_counts[e.status] += 1
        return relative_pose(e, self.cfg)


LIVE_HEADER = "week,tow_s,lat_deg,lon_deg,h_m,x_ecef_m,y_ecef_m,z_ecef_m,status,n_sat,latency_ms\n"


def run_live(
    pos: LivePositioner,
    epochs: Iterable[tuple[ObsData, NavData, Frame | None]],
    out: Path | None = None,
    max_epochs: int = 0,
    echo: Callable[[str], Any] | None = None,
    name: str | None = None,
    inputs: Sequence[Path] = (),
) -> dict[str, Any]:
    """Drive `pos` with epochs as they come (with their LiDAR frame when the source has
    one: detection, tracking and the gate then run per epoch too). Each fix is written (and
    flushed) to `out/live-<name>.csv` at once, so an interrupted run keeps every fix so far;
    the latency summary goes to `out/live-<name>.json` at the end (also on Ctrl-C). `out`
    may not hold or be among the `inputs` (files the epochs are read from)."""
    from fgnss.stages.obstacles import FrameObstacles

    name = name or pos.mode
    lat: list[float] = []
    n_ep = n_fix = 0
    f = None
    stage: FrameObstacles | None = None
    from fgnss.io.results import RunFolder, note_written, write_json

    folder = None if out is None else RunFolder(out, inputs=inputs)
    if folder is not None:
        folder.check()  # refuse a folder of someone else's (or a running) files before any input
    ok = False
    try:
        for obs, nav, frame in epochs:
            if folder is not None and f is None:  # the first epoch read: the inputs are good
                folder.start()
                csv_path = folder.out / f"live-{name}.csv"
                note_written(csv_path)
                f = csv_path.open("w")
                f.write(LIVE_HEADER)
            obstacles = None
            t_frame = time.perf_counter()
            if frame is not None:
                stage = stage or FrameObstacles(pos.cfg)
                obstacles = stage.step(frame, pos.last_v_enu_mps).obstacles
                if obstacles is None:  # no scan or no yaw: the gate sees nothing here
                    obstacles = EpochObstacles([], available=False)
            elif pos.cfg.graph.lidar_odometry and n_ep == 0:
                log.warning("graph.lidar_odometry: this stream has no LiDAR; no odometry")
            fix = pos.step(obs, nav, obstacles, frame=frame)
            if frame is not None:  # the latency includes the LiDAR stage
                fix.latency_s = time.perf_counter() - t_frame
            n_ep += 1
            wk, tw = week_tow(np.array([fix.t_ns]))
            week, tow = int(wk[0]), float(tw[0])
            have = bool(np.all(np.isfinite(fix.x_ecef_m)))
            if have:
                n_fix += 1
                lat.append(fix.latency_s)
            row = (
                f"{week},{tow:.3f},{fix.llh[0]:.9f},{fix.llh[1]:.9f},{fix.llh[2]:.4f},"
                f"{fix.x_ecef_m[0]:.4f},{fix.x_ecef_m[1]:.4f},{fix.x_ecef_m[2]:.4f},"
                f"{fix.status},{fix.n_sat},{fix.latency_s * 1e3:.3f}"
            )
            if f is not None:
                f.write(row.replace("nan", "") + "\n")
                f.flush()
            if echo is not None:
                echo(
                    f"{week} {tow:10.3f}  {fix.llh[0]:12.8f} {fix.llh[1]:13.8f} {fix.llh[2]:8.2f}"
                    f"  {fix.status:<10} n={fix.n_sat:<3} {fix.latency_s * 1e3:6.1f} ms"
                )
            if max_epochs and n_ep >= max_epochs:
                break
        ok = True
    finally:
        a = np.array(lat) * 1e3 if lat else np.array([np.nan])
        summary = {
            "mode": pos.mode,
            "name": name,
            "n_epochs": n_ep,
            "n_fixes": n_fix,
            "latency_ms": {
                "median": float(np.median(a)),
                "p99": float(np.percentile(a, 99)),
                "max": float(np.max(a)),
            },
        }
        if pos.odometry_counts:  # graph.lidar_odometry: the epochs' odometry by status
            summary["odometry"] = dict(pos.odometry_counts)
        if f is not None and folder is not None:
            f.close()
            write_json(folder.out / f"live-{name}.json", summary)
            folder.finish(ok, "" if ok else "interrupted or failed")
    return summary

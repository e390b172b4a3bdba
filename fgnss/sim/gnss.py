"""Simulated GNSS observations with ray-traced blockage and image-method NLOS reflections.

Per epoch and satellite: the true transmit time is iterated on the Sagnac-corrected range
(the model fgnss inverts); the pseudorange adds the receiver clock (bias + drift random
walk), the satellite clock and group delay, an ionosphere and troposphere with model error
beyond Klobuchar and Saastamoinen, C/N0- and elevation-dependent noise and AR(1) multipath.
A satellite whose direct ray hits a box is NLOS if a single specular reflection off a
street-facing facade reaches the antenna (extra path 2 d (u . n), C/N0 drop); otherwise it is
not tracked. With `gnss.nlos: false` blockage is switched off: every satellite above the
elevation mask is received directly (the open-sky check of the error model).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from fgnss.gnss import constants as k
from fgnss.gnss.corrections import klobuchar_bds_m, klobuchar_gps_m, saastamoinen_m, sagnac_m
from fgnss.gnss.ephemeris_types import KeplerEphemerides
from fgnss.gnss.frames import ecef_to_geodetic, enu_rotation, enu_to_azel, enu_to_ecef
from fgnss.gnss.orbits import kepler_at
from fgnss.gnss.time import BDT_MINUS_GPST_S, NS_PER_S, SECONDS_PER_WEEK, week_tow
from fgnss.sim.raycast import BoxScene
from fgnss.sim.scene import Box, Scene

FloatArray = npt.NDArray[np.float64]

OBS_TYPES = {"G": ["C1C", "L1C", "D1C", "S1C"], "C": ["C2I", "L2I", "D2I", "S2I"]}
FREQ = {"G": k.FREQ_L1_HZ, "C": k.FREQ_B1I_HZ}


@dataclass
class EpochObs:
    t_ns: int
    sats: list[str]
    values: list[list[float]]  # per satellite, OBS_TYPES order
    labels: list[tuple[str, str, float, int, float, float]]  # sat, label, delay, blocker, az, el
    lli: list[int] = field(default_factory=list)  # per satellite: the phase's LLI (1: slip)
    slips: list[tuple[str, int, bool]] = field(default_factory=list)  # sat, cycles, flagged


@dataclass
class Reflection:
    delay_m: float
    facade: int


@dataclass
class GnssSimulator:
    scene: Scene
    kep: KeplerEphemerides
    iono: dict[str, FloatArray]
    seed: int
    rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        self.cfg = self.scene.scenario.gnss
        self.rng = np.random.default_rng(self.seed + 2)
        sel = np.isin(self.kep.sys, self.cfg.systems)
        self.idx = np.flatnonzero(sel)
        n = self.idx.size
        self.iono_factor = 1.0 + self.cfg.iono_error + self.rng.normal(0, 0.05, n)
        self.mp = np.zeros(n)
        self.amb = self.rng.integers(-1000000, 1000000, n).astype(np.float64)
        # slips draw from their own stream: the other observables do not depend on them
        self.rng_slip = np.random.default_rng(self.seed + 11)
        self.clk_s = self.cfg.clock_bias_s
        self.drift = self.cfg.clock_drift_sps
        self.origin_llh = np.array(self.scene.scenario.origin_llh)
        yaw = self.scene.street_yaw_rad()
        c, s = np.cos(yaw), np.sin(yaw)
        self.r_enu_street = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self.static = BoxScene([b for b in self.scene.static if b.kind != "sidewalk"])
        self.static_boxes = [b for b in self.scene.static if b.kind != "sidewalk"]
        self.facades = self.scene.facades
        self.last_t: float | None = None

    def street_to_ecef(self, p_street: FloatArray) -> FloatArray:
        return enu_to_ecef(self.r_enu_street @ p_street, self.origin_llh)

    def antenna(self, t: float) -> tuple[FloatArray, FloatArray]:
        """Antenna position (street frame) and velocity (street frame) at t."""
        ext = self.scene.scenario.extrinsics
        p, v, pitch = self.scene.ego.pose(t)
        cp, sp = np.cos(pitch), np.sin(pitch)
        r_b = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        return p + r_b @ np.array(ext.antenna_xyz_m), np.array([v, 0.0, 0.0])

    def _blocked(
        self,
        origin: FloatArray,
        dirs: FloatArray,
        dyn: BoxScene | None,
        dyn_boxes: list[Box],
        t_max: FloatArray | float = 1e4,
    ) -> tuple[npt.NDArray[np.bool_], list[Box | None]]:
        hs = self.static.cast(origin, dirs)
        t_hit = hs.t_m
        who: list[Box | None] = [self.static_boxes[i] if i >= 0 else None for i in hs.box_index]
        if dyn is not None:
            hd = dyn.cast(origin, dirs)
            for j in np.flatnonzero(hd.t_m < t_hit):
                who[j] = dyn_boxes[hd.box_index[j]]
            t_hit = np.minimum(t_hit, hd.t_m)
        blocked = t_hit < t_max
        return blocked, [w if b else None for w, b in zip(who, blocked, strict=True)]

    def reflection(
        self, r: FloatArray, u: FloatArray, dyn: BoxScene | None, dyn_boxes: list[Box]
    ) -> Reflection | None:
        """Shortest single specular reflection off a facade bringing direction u to r."""
        best: Reflection | None = None
        cands = []
        for fi, f in enumerate(self.facades):
            d = (r[1] - f.y_m) * f.ny
            un = u[1] * f.ny
            if d <= 0 or un <= 1e-6:
                continue
            s = d / un
            p = r - 2 * d * np.array([0.0, f.ny, 0.0]) + s * u
            base = self.scene.slope * p[0] - 1.0
            if not (f.x0_m <= p[0] <= f.x1_m and base <= p[2] <= base + f.height_m):
                continue
            cands.append((2 * d * un, fi, p))
        if not cands:
            return None
        cands.sort(key=lambda c: c[0])
        for delay, fi, p in cands:
            leg = p - r
            dist = float(np.linalg.norm(leg))
            b1, _ = self._blocked(r, (leg / dist)[None], dyn, dyn_boxes, dist - 0.05)
            if b1[0]:
                continue
            n = np.array([0.0, self.facades[fi].ny, 0.0])
            b2, _ = self._blocked(p + 0.05 * n, u[None], dyn, dyn_boxes)
            if b2[0]:
                continue
            best = Reflection(float(delay), fi)
            break
        return best

    def epoch(self, t: float, t_ns: int) -> EpochObs:
        cfg = self.cfg
        dt = 0.0 if self.last_t is None else t - self.last_t
        if dt > 0:
            self.drift += self.rng.normal(0, cfg.clock_rw_sps * np.sqrt(dt))
            self.clk_s += self.drift * dt
            phi = np.exp(-dt / 20.0)
            self.mp = phi * self.mp + np.sqrt(1 - phi**2) * self.rng.normal(0, 1, self.mp.size)
        self.last_t = t
        r_s, v_s = self.antenna(t)
        x_rx = self.street_to_ecef(r_s)
        llh = ecef_to_geodetic(x_rx)
        rot = enu_rotation(llh[0], llh[1])
        v_ecef = rot.T @ (self.r_enu_street @ v_s)
        idx = self.idx
        # true transmit time: t_true = t_tag - dt_rx; iterate the light time
        tau = np.full(idx.size, 0.075)
        t_arr = np.full(idx.size, t_ns, dtype=np.int64)
        for _ in range(3):
            pos, vel, dts = kepler_at(self.kep, idx, t_arr, -self.clk_s - tau)
            rho = np.linalg.norm(pos - x_rx, axis=1) + sagnac_m(pos, x_rx[None, :])
            tau = rho / k.CLIGHT_MPS
        e_ecef = (pos - x_rx) / np.linalg.norm(pos - x_rx, axis=1)[:, None]
        e_enu = e_ecef @ rot.T
        az, el = enu_to_azel(e_enu)
        sys = self.kep.sys[idx]
        prn = self.kep.prn[idx]
        vis = el >= cfg.min_elevation_deg
        u_street = e_enu @ self.r_enu_street  # street-frame directions (row vectors)
        L = self.scene.scenario.street.length_m
        dyn_boxes = [b.at(t, L, self.scene.slope) for b in self.scene.moving]
        dyn_boxes = [b for b in dyn_boxes if np.hypot(b.x_m - r_s[0], b.y_m - r_s[1]) < 150]
        dyn = BoxScene(dyn_boxes) if dyn_boxes else None
        vi = np.flatnonzero(vis) if cfg.nlos else np.zeros(0, dtype=np.intp)
        blocked = np.zeros(idx.size, dtype=bool)
        blocker: list[Box | None] = [None] * idx.size
        if vi.size:
            b, who = self._blocked(r_s, u_street[vi], dyn, dyn_boxes)
            blocked[vi] = b
            for j, w in zip(vi, who, strict=True):
                blocker[j] = w
        # atmosphere (true = model * (1 + error))
        tow = float(week_tow(t_ns)[1])
        iono = klobuchar_gps_m(tow, llh[0], llh[1], az, el, self.iono["GPS"])
        if "BDS" in self.iono:
            sow_bdt = np.mod(tow + BDT_MINUS_GPST_S, SECONDS_PER_WEEK)
            iono_c = klobuchar_bds_m(sow_bdt, llh[0], llh[1], az, el, self.iono["BDS"])
        else:
            iono_c = iono * (k.FREQ_L1_HZ / k.FREQ_B1I_HZ) ** 2
        iono = np.where(sys == "C", iono_c, iono) * self.iono_factor
        tropo = saastamoinen_m(llh[0], llh[2], el) * (1.0 + cfg.tropo_error)
        sin_el = np.sin(np.radians(np.maximum(el, 1.0)))
        cn0 = np.clip(34.0 + 14.0 * sin_el + self.rng.normal(0, 1.0, idx.size), 20.0, 52.0)
        delay = np.zeros(idx.size)
        label = np.full(idx.size, "los", dtype="<U14")
        blk_id = np.full(idx.size, -1)
        tracked = vis.copy()
        for j in np.flatnonzero(blocked):
            w = blocker[j]
            ref = self.reflection(r_s, u_street[j], dyn, dyn_boxes)
            if ref is None:
                tracked[j] = False
                continue
            delay[j] = ref.delay_m
            label[j] = "nlos_bus" if w is not None and w.kind == "bus" else "nlos_building"
            blk_id[j] = -1 if w is None else w.id
            cn0[j] -= self.rng.uniform(*cfg.nlos_cn0_loss_dbhz)
        cn0 = np.clip(cn0, 12.0, 55.0)
        sigma = cfg.noise_m_at_45dbhz * 10.0 ** ((45.0 - cn0) / 20.0)
        mp = cfg.multipath_m * np.minimum(1.0 / sin_el, 5.0) * self.mp
        tgd = self.kep["tgd1_s"][idx]
        pr = (
            rho
            + k.CLIGHT_MPS * (self.clk_s - dts + tgd)
            + iono
            + tropo
            + mp
            + delay
            + self.rng.normal(0, 1, idx.size) * sigma
        )
        lam = np.where(sys == "C", k.CLIGHT_MPS / FREQ["C"], k.CLIGHT_MPS / FREQ["G"])
        rate = np.sum((vel - v_ecef) * e_ecef, axis=1)
        _, _, dts2 = kepler_at(self.kep, idx, t_arr, -self.clk_s - tau + 1.0)
        dop = -(rate + k.CLIGHT_MPS * (self.drift - (dts2 - dts))) / lam
        slipped = np.zeros(idx.size, dtype=bool)
        flagged = np.zeros(idx.size, dtype=bool)
        if cfg.slip_prob > 0:
            draw = self.rng_slip.random((3, idx.size))
            slipped = tracked & (draw[0] < cfg.slip_prob)
            size = 1 + np.floor(draw[1] * cfg.slip_max_cycles)
            cycles = np.where(draw[2] < 0.5, -size, size)
            self.amb = self.amb + np.where(slipped, cycles, 0.0)
            flagged = slipped & (self.rng_slip.random(idx.size) < cfg.slip_flagged_frac)
        phase_mp = cfg.phase_multipath_m * np.minimum(1.0 / sin_el, 5.0) * self.mp
        carrier = (
            rho + k.CLIGHT_MPS * (self.clk_s - dts) - iono + tropo + delay + phase_mp
        ) / lam + self.amb
        carrier += self.rng.normal(0, 1, idx.size) * cfg.phase_noise_cyc
        sats, values, labels, lli, slips = [], [], [], [], []
        order = np.lexsort((prn, sys == "C"))
        for j in order:
            if not tracked[j]:
                continue
            name = f"{sys[j]}{int(prn[j]):02d}"
            sats.append(name)
            values.append(
                [float(pr[j]), float(carrier[j]), float(dop[j]), float(np.round(cn0[j], 1))]
            )
            labels.append(
                (name, str(label[j]), float(delay[j]), int(blk_id[j]), float(az[j]), float(el[j]))
            )
            lli.append(int(flagged[j]))
            if slipped[j]:
                slips.append((name, int(cycles[j]), bool(flagged[j])))
        return EpochObs(t_ns, sats, values, labels, lli, slips)


def gnss_rate_times(duration_s: float, rate_hz: float) -> FloatArray:
    return np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz)


def epoch_ns(start_ns: int, t_s: float) -> int:
    return start_ns + round(t_s * NS_PER_S)

"""Tracking of tall vehicles across scans: constant-velocity prediction in the LiDAR frame,
gated nearest-neighbour association (Hungarian), tracks kept while briefly unseen.

A bus seen whole in one scan keeps its full length while later only part of it is visible
(approaching or leaving), and a scan in which its points are missing (occlusion, a missed
detection) is bridged by the prediction for up to `max_missed` scans. `confidence` rises with
consecutive hits and decays with misses; the gate uses it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import linear_sum_assignment

from fgnss.lidar.detect import Obstacle


@dataclass
class Track:
    id: int
    obs: Obstacle
    vel_mps: np.ndarray  # (2,) in the LiDAR frame
    t_s: float
    hits: int = 1
    missed: int = 0
    full_length_m: float = 0.0
    confidence: float = 0.5


@dataclass
class Tracker:
    gate_m: float = 3.0
    max_missed: int = 3
    max_speed_mps: float = 25.0  # relative to the ego
    coast_range_m: float = 30.0  # unseen tracks are kept only this close
    min_hits_to_coast: int = 4
    tracks: list[Track] = field(default_factory=list)
    next_id: int = 1

    def _predict(self, tr: Track, t: float) -> np.ndarray:
        dt = t - tr.t_s
        return tr.obs.center_m[:2] + tr.vel_mps * dt

    def update(
        self, t_s: float, detections: list[Obstacle], d_yaw_rad: float = 0.0
    ) -> list[Obstacle]:
        """Associate a scan's detections; returns confirmed and predicted obstacles with ids.

        `d_yaw_rad`: the ego's yaw change since the previous scan (rotates old tracks).
        """
        if d_yaw_rad:
            c, s = np.cos(-d_yaw_rad), np.sin(-d_yaw_rad)
            rot = np.array([[c, -s], [s, c]])
            for tr in self.tracks:
                cm = tr.obs.center_m.copy()
                cm[:2] = rot @ cm[:2]
                edge = tr.obs.top_edge_m.copy()
                edge[:, :2] = edge[:, :2] @ rot.T
                tr.obs = replace(
                    tr.obs, center_m=cm, top_edge_m=edge, yaw_rad=tr.obs.yaw_rad - d_yaw_rad
                )
                tr.vel_mps = rot @ tr.vel_mps
        pred = np.array([self._predict(tr, t_s) for tr in self.tracks]).reshape(-1, 2)
        det = np.array([d.center_m[:2] for d in detections]).reshape(-1, 2)
        matched: dict[int, int] = {}
        if len(pred) and len(det):
            # distance measured across the vehicle axis counts fully, along it half: a bus
            # whose visible part shifts along its side stays the same bus
            diff = det[None, :, :] - pred[:, None, :]
            yaws = np.array([tr.obs.yaw_rad for tr in self.tracks])[:, None]
            along = diff[..., 0] * np.cos(yaws) + diff[..., 1] * np.sin(yaws)
            across = -diff[..., 0] * np.sin(yaws) + diff[..., 1] * np.cos(yaws)
            cost = np.hypot(0.5 * along, across)
            ri, ci = linear_sum_assignment(cost)
            for r, c in zip(ri, ci, strict=True):
                if cost[r, c] <= self.gate_m:
                    matched[int(c)] = int(r)
        out: list[Obstacle] = []
        seen = set()
        for di, d in enumerate(detections):
            if di in matched:
                tr = self.tracks[matched[di]]
                seen.add(tr.id)
                dt = max(t_s - tr.t_s, 1e-3)
                # velocity from the box end nearest the sensor (stable while the visible part of
                # a long vehicle changes), projected on the vehicle axis (it moves along it)
                v_new = (_anchor(d) - _anchor_like(tr.obs, d)) / dt
                ax = np.array([np.cos(d.yaw_rad), np.sin(d.yaw_rad)])
                v_new = ax * float(v_new @ ax)
                v = 0.5 * tr.vel_mps + 0.5 * v_new if tr.hits > 1 else v_new
                speed = float(np.hypot(*v))
                tr.vel_mps = v if speed <= self.max_speed_mps else v * (self.max_speed_mps / speed)
                tr.full_length_m = max(tr.full_length_m, d.length_m)
                tr.obs, tr.t_s = d, t_s
                tr.hits += 1
                tr.missed = 0
                tr.confidence = min(1.0, tr.confidence + 0.25)
            else:
                tr = Track(self.next_id, d, np.zeros(2), t_s, full_length_m=d.length_m)
                self.next_id += 1
                self.tracks.append(tr)
                seen.add(tr.id)
            out.append(replace(d, track_id=tr.id, score=max(d.score, tr.confidence)))
        keep: list[Track] = []
        for tr in self.tracks:
            if tr.id not in seen:
                tr.missed += 1
                tr.confidence *= 0.6
                if tr.missed > self.max_missed or tr.hits < self.min_hits_to_coast:
                    continue
                c = tr.obs.center_m.copy()
                c[:2] = self._predict(tr, t_s)
                if float(np.hypot(*c[:2])) > self.coast_range_m:
                    continue
                edge = tr.obs.top_edge_m + (c - tr.obs.center_m)
                tr.obs = replace(tr.obs, center_m=c, top_edge_m=edge, predicted=True)
                tr.t_s = t_s
                out.append(replace(tr.obs, track_id=tr.id, score=tr.confidence, predicted=True))
            keep.append(tr)
        self.tracks = keep
        return out


def _ends(o: Obstacle) -> tuple[np.ndarray, np.ndarray]:
    ax = np.array([np.cos(o.yaw_rad), np.sin(o.yaw_rad)]) * o.length_m / 2
    return o.center_m[:2] - ax, o.center_m[:2] + ax


def _anchor(o: Obstacle) -> np.ndarray:
    """The end of the box nearest the sensor (origin)."""
    a, b = _ends(o)
    return a if np.hypot(*a) <= np.hypot(*b) else b


def _anchor_like(prev: Obstacle, cur: Obstacle) -> np.ndarray:
    """The end of `prev` that corresponds to `cur`'s anchor (same side along the axis)."""
    a, b = _ends(prev)
    ca, cb = _ends(cur)
    cur_is_a = np.hypot(*ca) <= np.hypot(*cb)
    return a if cur_is_a else b

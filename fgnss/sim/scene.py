"""The simulated street: static boxes (buildings, sidewalks, poles, parked cars), moving
boxes (buses, cars) and the ego trajectory, all in the street frame (x along the street,
y to the left, z up; the road surface is z = slope * x)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.sim.scenario import Scenario, StreetConfig

FloatArray = npt.NDArray[np.float64]

KINDS = ("ground", "sidewalk", "building", "pole", "car", "bus")
LANE_HALF_M = 1.75


@dataclass
class Box:
    """An oriented box: centre of its base footprint at z = base_z_m, yaw about z (rad)."""

    id: int
    kind: str
    length_m: float
    width_m: float
    height_m: float
    x_m: float
    y_m: float
    base_z_m: float
    yaw_rad: float = 0.0
    speed_mps: float = 0.0  # along its heading; wraps around the street
    cls: str = ""  # vehicle class (double_decker, car)

    def at(self, t_s: float, street_len_m: float, slope: float) -> Box:
        """This box at time t (moving boxes advance along their heading and wrap)."""
        if self.speed_mps == 0.0:
            return self
        x = (self.x_m + np.cos(self.yaw_rad) * self.speed_mps * t_s) % street_len_m
        return Box(
            self.id,
            self.kind,
            self.length_m,
            self.width_m,
            self.height_m,
            float(x),
            self.y_m,
            slope * float(x),
            self.yaw_rad,
            self.speed_mps,
            self.cls,
        )

    def corners(self) -> FloatArray:
        """The 8 corners (8, 3) in the street frame."""
        lx, wy = self.length_m / 2.0, self.width_m / 2.0
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        pts = []
        for z in (0.0, self.height_m):
            for dx, dy in ((-lx, -wy), (lx, -wy), (lx, wy), (-lx, wy)):
                pts.append(
                    [self.x_m + c * dx - s * dy, self.y_m + s * dx + c * dy, self.base_z_m + z]
                )
        return np.array(pts)

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class Facade:
    """A street-facing building face: the plane y = y_m with inward normal (0, ny, 0)."""

    building_id: int
    y_m: float
    ny: float
    x0_m: float
    x1_m: float
    height_m: float


@dataclass
class EgoTrajectory:
    """1-D motion along the street sampled finely; queried by interpolation."""

    t_s: FloatArray
    x_m: FloatArray
    v_mps: FloatArray
    y_m: float
    slope: float
    base_z_m: float = 0.0

    def pose(self, t: float) -> tuple[FloatArray, float, float]:
        """Body position (street frame), speed (m/s) and pitch (rad, REP-103) at time t."""
        x = float(np.interp(t, self.t_s, self.x_m))
        v = float(np.interp(t, self.t_s, self.v_mps))
        z = self.slope * x + self.base_z_m
        return np.array([x, self.y_m, z]), v, -float(np.arctan(self.slope))


@dataclass
class Scene:
    scenario: Scenario
    static: list[Box]
    moving: list[Box]
    facades: list[Facade]
    ego: EgoTrajectory
    meta: dict[str, Any] = field(default_factory=dict)
    # the road's unevenness: rows (kx, ky (rad/m), phase (rad), amplitude (m)) of cosine waves
    ground_waves: FloatArray = field(default_factory=lambda: np.zeros((0, 4)))

    @property
    def slope(self) -> float:
        return self.scenario.street.slope_pct / 100.0

    def boxes_at(self, t_s: float) -> list[Box]:
        L = self.scenario.street.length_m
        return self.static + [b.at(t_s, L, self.slope) for b in self.moving]

    def ground_relief_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray:
        """The road surface above the plane z = slope * x at (x, y) (m, street frame)."""
        out = np.zeros(np.shape(x_m))
        for kx, ky, ph, amp in self.ground_waves:
            out += amp * np.cos(kx * x_m + ky * y_m + ph)
        return out

    def street_yaw_rad(self) -> float:
        """ENU yaw of the street +x axis (counter-clockwise from east)."""
        return float(np.radians(90.0 - self.scenario.street.azimuth_deg))

    def to_json(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario.model_dump(mode="json"),
            "street_yaw_enu_rad": self.street_yaw_rad(),
            "static_boxes": [b.to_json() for b in self.static],
            "moving_boxes": [b.to_json() for b in self.moving],
            "facades": [f.__dict__ for f in self.facades],
            **self.meta,
        }


def _ego_profile(sc: Scenario) -> EgoTrajectory:
    e = sc.ego
    dt = 0.02
    n = int(sc.duration_s / dt) + 2
    t = np.arange(n, dtype=np.float64) * dt
    x = np.full(n, e.start_x_m)
    v = np.zeros(n)
    slope = sc.street.slope_pct / 100.0
    base = (
        sc.street.kerb_height_m
        if abs(e.lane_y_m) > sc.street.width_m / 2 - sc.street.sidewalk_m
        else 0.0
    )
    if e.mode == "static":
        return EgoTrajectory(t, x, v, e.lane_y_m, slope, base)
    stops = sorted(s for s in e.stops_x_m if s > e.start_x_m)
    wait = 0.0
    xi, vi = e.start_x_m, 0.0
    for k in range(1, n):
        if wait > 0:
            wait -= dt
            vi = 0.0
        else:
            nxt = next((s for s in stops if s > xi + 0.05), None)
            brake = nxt is not None and (nxt - xi) <= vi * vi / (2 * e.accel_mps2) + 0.5
            if brake and nxt is not None:
                vi = max(vi - e.accel_mps2 * dt, 0.0)
                if vi == 0.0 or nxt - xi < 0.1:
                    vi = 0.0
                    wait = e.stop_s
                    stops.remove(nxt)
            else:
                vi = min(vi + e.accel_mps2 * dt, e.cruise_mps)
        xi = min(xi + vi * dt, sc.street.length_m - 5.0)
        x[k], v[k] = xi, vi
    return EgoTrajectory(t, x, v, e.lane_y_m, slope, base)


def build_scene(sc: Scenario, seed: int) -> Scene:
    """A deterministic scene for a scenario and seed."""
    rng = np.random.default_rng(seed)
    st = sc.street
    L, half = st.length_m, st.width_m / 2.0
    slope = st.slope_pct / 100.0
    road_half = half - st.sidewalk_m
    boxes: list[Box] = []
    moving: list[Box] = []
    facades: list[Facade] = []

    def add(
        kind: str,
        l: float,
        w: float,
        h: float,
        x: float,
        y: float,
        z: float = 0.0,
        yaw: float = 0.0,
        speed: float = 0.0,
        cls: str = "",
    ) -> Box:
        b = Box(len(boxes) + len(moving), kind, l, w, h, x, y, z, yaw, speed, cls)
        boxes.append(b)
        return b

    # sidewalks (kerbs) on both sides, in segments so the slope follows the road
    seg = 50.0
    for side in (-1, 1):
        for x0 in np.arange(0.0, L, seg):
            xc = x0 + seg / 2
            add(
                "sidewalk",
                seg,
                st.sidewalk_m,
                st.kerb_height_m,
                xc,
                side * (half - st.sidewalk_m / 2),
                slope * xc,
            )
    # buildings: rows of boxes with gaps, facades flush with the street edge
    depth = 25.0
    for side in (-1, 1):
        x = -10.0
        while x < L + 10.0:
            if rng.random() < st.gap_probability:
                x += rng.uniform(*st.gap_m)
            bl = rng.uniform(*st.building_length_m)
            heights = (
                st.near_side_height_m
                if side < 0 and st.near_side_height_m
                else st.building_height_m
            )
            bh = rng.uniform(*heights)
            xc = x + bl / 2
            b = add("building", bl, depth, bh, xc, side * (half + depth / 2), slope * xc - 1.0)
            facades.append(Facade(b.id, side * half, -float(side), x, x + bl, bh))
            x += bl
    # poles on the kerb edge
    n_poles = int(L / 100.0 * sc.traffic.poles_per_100m)
    for _ in range(n_poles):
        xc = rng.uniform(0, L)
        side = rng.choice([-1, 1])
        add("pole", 0.3, 0.3, 6.0, xc, side * (road_half + 0.4), slope * xc + st.kerb_height_m)
    bc = sc.buses
    # lateral layout: 3.5 m lanes from the centre line (configurable per scenario), parking
    # strips at the kerbs; the ego drives towards +x on the -y side
    park_y = road_half - 1.35
    lanes_same = list(bc.lanes_same_y_m)
    lanes_opp = list(bc.lanes_opposite_y_m)

    def bus(x: float, y: float, yaw: float, speed: float) -> Box:
        bl = rng.uniform(*bc.length_m)
        bh = rng.uniform(*bc.height_m)
        b = Box(
            len(boxes) + len(moving),
            "bus",
            bl,
            bc.width_m,
            bh,
            x,
            y,
            slope * x,
            yaw,
            speed,
            "double_decker",
        )
        return b

    # parked buses at stops, both sides of the street
    for xs in bc.stops_x_m:
        for k in range(bc.parked_per_stop):
            boxes.append(bus(xs - k * 14.0, -park_y, 0.0, 0.0))
        if bc.parked_per_stop:
            boxes.append(bus(xs + 30.0, park_y, np.pi, 0.0))
    # moving traffic: every lane has one speed, so vehicles keep their gaps and never overlap
    # (they wrap around the street); buses are spread over the lanes, cars fill large gaps
    lanes = [(y, 0.0) for y in lanes_same] + [(y, np.pi) for y in lanes_opp]
    n_parked_cars = sc.traffic.cars // 2
    n_moving_cars = sc.traffic.cars - n_parked_cars
    for li, (lane, yaw) in enumerate(lanes):
        n_b = bc.moving_count // len(lanes) + (1 if li < bc.moving_count % len(lanes) else 0)
        lengths = rng.uniform(*bc.length_m, size=n_b)
        min_gap = 4.0
        free = L - lengths.sum() - n_b * min_gap
        while free < 0 and n_b > 0:
            n_b -= 1
            lengths = lengths[:n_b]
            free = L - lengths.sum() - n_b * min_gap
        if n_b == 0:
            continue
        gaps = min_gap + rng.dirichlet(np.ones(n_b)) * free
        speed = float(rng.uniform(*bc.speed_mps))
        rear = float(rng.uniform(0, L))
        cars_here = n_moving_cars // len(lanes)
        for bl, gap in zip(lengths, gaps, strict=True):
            xb = (rear + bl / 2) % L
            bh = rng.uniform(*bc.height_m)
            moving.append(
                Box(
                    len(boxes) + len(moving),
                    "bus",
                    float(bl),
                    bc.width_m,
                    float(bh),
                    xb,
                    lane,
                    slope * xb,
                    yaw,
                    speed,
                    "double_decker",
                )
            )
            if cars_here > 0 and gap > 4.5 + 2 * min_gap:
                xc = (rear + bl + gap / 2) % L
                moving.append(
                    Box(
                        len(boxes) + len(moving),
                        "car",
                        4.5,
                        1.8,
                        1.5,
                        xc,
                        lane,
                        slope * xc,
                        yaw,
                        speed,
                        "car",
                    )
                )
                cars_here -= 1
            rear += bl + gap
    # parked cars at the kerbs (not at bus stops)
    for _ in range(n_parked_cars):
        x = rng.uniform(0, L)
        y = rng.choice([-1, 1]) * (road_half - 1.1)
        if any(abs(x - xs) < 40.0 for xs in bc.stops_x_m):
            continue
        add("car", 4.5, 1.8, 1.5, x, y, slope * x, 0.0, 0.0, "car")
    _add_relief(st, facades, slope, np.random.default_rng([seed, 11]), add)
    ego = _ego_profile(sc)
    waves = _ground_waves(st.ground_roughness_m, np.random.default_rng([seed, 12]))
    return Scene(sc, boxes, moving, facades, ego, {"seed": seed}, waves)


def _ground_waves(rms_m: float, rng: np.random.Generator, n: int = 12) -> FloatArray:
    """`n` cosine waves of 2-20 m wavelength in random directions whose sum has RMS `rms_m`."""
    if rms_m <= 0:
        return np.zeros((0, 4))
    lam = np.exp(rng.uniform(np.log(2.0), np.log(20.0), n))
    ang = rng.uniform(0.0, np.pi, n)
    k = 2 * np.pi / lam
    amp = np.full(n, rms_m * np.sqrt(2.0 / n))
    return np.column_stack([k * np.cos(ang), k * np.sin(ang), rng.uniform(0, 2 * np.pi, n), amp])


def _add_relief(
    st: StreetConfig,
    facades: list[Facade],
    slope: float,
    rng: np.random.Generator,
    add: Callable[..., Box],
) -> None:
    """Pilasters on every facade (`street.relief_*`; their own random stream, so the rest of
    a seed's scene is unchanged): boxes centred on the facade plane, standing
    `relief_depth_m` out of it, from the building's base to its roof."""
    if st.relief_depth_m <= 0 or st.relief_spacing_m[1] <= 0:
        return
    for f in facades:
        xc = (f.x0_m + f.x1_m) / 2
        top = slope * xc - 1.0 + f.height_m  # the building's roof (its base is 1 m below)
        x = f.x0_m + rng.uniform(0.0, st.relief_spacing_m[1])
        while x < f.x1_m - 0.5:
            w = float(rng.uniform(*st.relief_width_m))
            base = slope * x - 1.0
            add("building", w, 2 * st.relief_depth_m, top - base, x, f.y_m, base)
            x += float(rng.uniform(*st.relief_spacing_m))

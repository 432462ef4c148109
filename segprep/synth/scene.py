"""Procedural street scene: road geometry, object layout and the primitive tables the ray caster reads.

World frame: z up, ground at z = 0. The road centreline is a circular arc of radius `Road.radius`
curving left, through the origin with heading +x at arc length s = 0. Every ground point has road
coordinates (s, d): s arc length along the centreline, d lateral offset (+ left). The cross-section by
|d| (both sides mirror each other):

    0 .. 3.75    road, two lanes (the ego drives in the right lane, d = -1.875, towards +s)
    3.75 .. 6.5  kerb-side strip at road level: parking (parked vehicles) or road shoulder (cones, barriers)
    6.5          kerb: a vertical step up of KERB_H = 0.15 m
    6.5 .. 9.5   sidewalk (poles, signs, pedestrians, bicycles)
    9.5 .. 15.5  terrain (trees, hedges, fences)
    >= 15.5      buildings (terrain under and between them)

Objects are composed of primitives: oriented boxes (yaw about z), vertical frusta (cylinders and cones,
axis along z) and axis-aligned ellipsoids with rx == ry. Each instance has exactly one material.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from segprep.labels import SYNTH_MATERIALS

MAT = {name: i for i, name in enumerate(SYNTH_MATERIALS)}

ROAD_HALF = 3.75  # |d| of the road edge (two 3.75 m lanes)
KERB_D = 6.5  # |d| of the kerb face
KERB_H = 0.15  # sidewalk / terrain height above the road
SIDEWALK_END = 9.5
BUILDING_D = 15.5  # nearest building front
EGO_D = -ROAD_HALF / 2  # centre of the ego (right) lane
BLOCK = 50.0  # nominal length of one repeating street block per side
PARKING = (0.0, 30.0)  # block-local s range of the parking zone; the rest is shoulder (work zone)

BOX, FRUSTUM, ELLIPSOID = 0, 1, 2


@dataclass(frozen=True)
class Road:
    """Circular road centreline with centre (0, radius): left curve through the origin, heading +x."""

    radius: float

    def to_world(self, s, d):
        """Road coordinates (s, d) -> world (x, y) and the centreline heading (rad) at s."""
        theta = np.asarray(s, dtype=np.float64) / self.radius
        r = self.radius - np.asarray(d, dtype=np.float64)
        return r * np.sin(theta), self.radius - r * np.cos(theta), theta

    def to_sd(self, x, y):
        """World (x, y) -> road coordinates (s, d); valid for |s| < pi * radius."""
        vy = np.asarray(y, dtype=np.float64) - self.radius
        return self.radius * np.arctan2(x, -vy), self.radius - np.hypot(x, vy)


@dataclass
class Primitives:
    """Struct-of-arrays primitive tables in the world frame.

    Global primitive index g runs over boxes, then frusta, then ellipsoids; `kind[g]` and `local[g]`
    map it back to a row of its table.
    boxes:      center (B, 3), half (B, 3) half-extents along (heading, left, up), yaw (B,)
    frusta:     xy (F, 2), z (F, 2) bottom/top, r (F, 2) bottom/top radius
    ellipsoids: center (E, 3), radii (E, 3) (rx == ry)
    per primitive: material (P,) int16, instance (P,) int32 (> 0), color (P, 3) float32 linear RGB in [0, 1]
    """

    box_center: np.ndarray
    box_half: np.ndarray
    box_yaw: np.ndarray
    fru_xy: np.ndarray
    fru_z: np.ndarray
    fru_r: np.ndarray
    ell_center: np.ndarray
    ell_radii: np.ndarray
    material: np.ndarray
    instance: np.ndarray
    color: np.ndarray
    kind: np.ndarray = field(init=False)
    local: np.ndarray = field(init=False)

    def __post_init__(self):
        counts = [len(self.box_center), len(self.fru_xy), len(self.ell_center)]
        self.kind = np.repeat(np.arange(3, dtype=np.int8), counts)
        self.local = np.concatenate([np.arange(n) for n in counts]).astype(np.int64)

    def __len__(self) -> int:
        return len(self.kind)

    def bounds(self) -> np.ndarray:
        """(P, 5) bounding vertical cylinders (cx, cy, radius, z0, z1)."""
        b = np.column_stack([self.box_center[:, :2], np.hypot(self.box_half[:, 0], self.box_half[:, 1]),
                             self.box_center[:, 2] - self.box_half[:, 2], self.box_center[:, 2] + self.box_half[:, 2]])
        f = np.column_stack([self.fru_xy, self.fru_r.max(axis=1), self.fru_z])
        e = np.column_stack([self.ell_center[:, :2], self.ell_radii[:, :2].max(axis=1),
                             self.ell_center[:, 2] - self.ell_radii[:, 2], self.ell_center[:, 2] + self.ell_radii[:, 2]])
        return np.concatenate([b, f, e]).reshape(-1, 5)

    def corners(self) -> np.ndarray:
        """(P, 8, 3) corners of a box enclosing each primitive (the box itself for boxes); corner k has
        bit 0 / 1 / 2 of k selecting the +x / +y / +z side."""
        sign = np.array([[(k >> a & 1) * 2 - 1 for a in range(3)] for k in range(8)], dtype=np.float64)
        c, s = np.cos(self.box_yaw)[:, None], np.sin(self.box_yaw)[:, None]
        loc = sign[None] * self.box_half[:, None]
        box = np.stack([c * loc[..., 0] - s * loc[..., 1], s * loc[..., 0] + c * loc[..., 1], loc[..., 2]], -1)
        box += self.box_center[:, None]
        bnd = self.bounds()[len(self.box_center):]
        mid = np.column_stack([bnd[:, :2], bnd[:, 3:].mean(axis=1)])
        half = np.column_stack([bnd[:, 2], bnd[:, 2], (bnd[:, 4] - bnd[:, 3]) / 2])
        axis = mid[:, None] + sign[None] * half[:, None]
        return np.concatenate([box, axis]).reshape(-1, 8, 3)


@dataclass
class Instance:
    """World-frame bounding box of one instance: center (3,), size (width, length, height), yaw."""

    id: int
    material: str
    center: np.ndarray
    size: np.ndarray
    yaw: float


@dataclass
class Scene:
    road: Road
    prims: Primitives
    instances: list[Instance]
    parking: dict[int, np.ndarray]  # side (+1 left, -1 right) -> (Z, 2) sorted [s0, s1) parking zones


class _Builder:
    """Collects objects given in road coordinates; parts are in the object frame (x heading, y left, z up)."""

    def __init__(self, road: Road):
        self.road = road
        self.rows = {BOX: [], FRUSTUM: [], ELLIPSOID: []}  # (geometry..., material, instance, color)
        self.instances: list[Instance] = []

    def add(self, material: str, s: float, d: float, z: float, yaw_off: float, parts: list[tuple]) -> int:
        """Add one instance at road coordinates (s, d), base height z, heading = road heading + yaw_off.

        parts: ("box", (x, y, z), (length, width, height), color) with (x, y, z) the bottom centre,
               ("frustum", (x, y, z), (height, r0, r1), color) with (x, y, z) the bottom centre,
               ("ellipsoid", (x, y, z), (r, rz), color) with (x, y, z) the centre.
        """
        x0, y0, theta = self.road.to_world(s, d)
        yaw = float(np.angle(np.exp(1j * (theta + yaw_off))))
        c, sn = np.cos(yaw), np.sin(yaw)
        iid = len(self.instances) + 1
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for kind, (px, py, pz), size, color in parts:
            wx, wy, wz = x0 + c * px - sn * py, y0 + sn * px + c * py, z + pz
            if kind == "box":
                ln, wd, h = size
                ext = np.array([ln / 2, wd / 2, 0.0]), np.array([ln / 2, wd / 2, h])
                self.rows[BOX].append(((wx, wy, wz + h / 2), (ln / 2, wd / 2, h / 2), yaw, MAT[material], iid, color))
            elif kind == "frustum":
                h, r0, r1 = size
                r = max(r0, r1)
                ext = np.array([r, r, 0.0]), np.array([r, r, h])
                self.rows[FRUSTUM].append(((wx, wy), (wz, wz + h), (r0, r1), MAT[material], iid, color))
            else:
                r, rz = size
                ext = np.array([r, r, rz]), np.array([r, r, rz])
                self.rows[ELLIPSOID].append(((wx, wy, wz), (r, r, rz), MAT[material], iid, color))
            p = np.array([px, py, pz])
            lo, hi = np.minimum(lo, p - ext[0]), np.maximum(hi, p + ext[1])
        mid = (lo + hi) / 2
        center = np.array([x0 + c * mid[0] - sn * mid[1], y0 + sn * mid[0] + c * mid[1], z + mid[2]])
        size = np.array([hi[1] - lo[1], hi[0] - lo[0], hi[2] - lo[2]])
        self.instances.append(Instance(iid, material, center, size, yaw))
        return iid

    def build(self) -> Primitives:
        def col(rows, i, width):
            return np.array([r[i] for r in rows], dtype=np.float64).reshape(-1, width)

        b, f, e = self.rows[BOX], self.rows[FRUSTUM], self.rows[ELLIPSOID]
        every = b + f + e
        return Primitives(
            box_center=col(b, 0, 3), box_half=col(b, 1, 3), box_yaw=col(b, 2, 1)[:, 0],
            fru_xy=col(f, 0, 2), fru_z=col(f, 1, 2), fru_r=col(f, 2, 2),
            ell_center=col(e, 0, 3), ell_radii=col(e, 1, 3),
            material=np.array([r[-3] for r in every], dtype=np.int16),
            instance=np.array([r[-2] for r in every], dtype=np.int32),
            color=np.array([r[-1] for r in every], dtype=np.float32).reshape(-1, 3),
        )


# --- colours (linear RGB in [0, 1]) ---------------------------------------------------------
CAR_PAINT = np.array([[0.75, 0.08, 0.06], [0.08, 0.22, 0.62], [0.88, 0.88, 0.86], [0.10, 0.10, 0.11],
                      [0.55, 0.57, 0.60], [0.12, 0.42, 0.22], [0.80, 0.62, 0.10], [0.35, 0.12, 0.40]])
FACADE = np.array([[0.72, 0.64, 0.52], [0.62, 0.30, 0.22], [0.80, 0.78, 0.74], [0.50, 0.52, 0.55],
                   [0.78, 0.70, 0.45], [0.55, 0.45, 0.38]])
CLOTHES = np.array([[0.15, 0.20, 0.45], [0.60, 0.10, 0.12], [0.20, 0.20, 0.22], [0.85, 0.85, 0.80],
                    [0.20, 0.45, 0.25], [0.85, 0.55, 0.15]])
SIGN = np.array([[0.85, 0.08, 0.08], [0.10, 0.30, 0.80], [0.95, 0.80, 0.10], [0.92, 0.92, 0.92]])
GLASS = (0.10, 0.12, 0.16)
TYRE = (0.05, 0.05, 0.05)


def _jitter(rng, color, amount=0.08):
    return tuple(np.clip(np.asarray(color) * (1 + rng.uniform(-amount, amount)) + rng.uniform(-0.03, 0.03, 3), 0, 1))


# --- objects (object frame: x forward, y left, z up; z = 0 on the supporting surface) ------
def car_parts(rng, length, width):
    paint = _jitter(rng, CAR_PAINT[rng.integers(len(CAR_PAINT))], 0.05)
    wx, wy = length / 2 - 0.8, width / 2 - 0.12
    wheels = [("box", (sx * wx, sy * wy, 0.0), (0.64, 0.22, 0.62), TYRE) for sx in (-1, 1) for sy in (-1, 1)]
    return [("box", (0.0, 0.0, 0.3), (length, width, 0.65), paint),
            ("box", (-0.08 * length, 0.0, 0.95), (0.52 * length, width - 0.14, 0.5), GLASS)] + wheels


def truck_parts(rng, length):
    cab = _jitter(rng, CAR_PAINT[rng.integers(len(CAR_PAINT))], 0.05)
    cargo = _jitter(rng, (0.85, 0.85, 0.82), 0.1)
    cab_l = 2.3
    return [("box", (0.0, 0.0, 0.45), (length, 2.2, 0.5), (0.12, 0.12, 0.12)),
            ("box", (length / 2 - cab_l / 2, 0.0, 0.45), (cab_l, 2.4, 2.6), cab),
            ("box", (-cab_l / 2 - 0.05, 0.0, 0.95), (length - cab_l - 0.1, 2.45, 2.75), cargo)]


def bus_parts(rng, length):
    body = _jitter(rng, [(0.85, 0.62, 0.08), (0.75, 0.12, 0.10), (0.20, 0.45, 0.75)][rng.integers(3)], 0.05)
    return [("box", (0.0, 0.0, 0.35), (length, 2.55, 2.85), body)]


def pedestrian_parts(rng, height):
    r = rng.uniform(0.19, 0.24)
    legs, torso = 0.47 * height, height - 0.26
    return [("frustum", (0.0, 0.0, 0.0), (legs, 0.75 * r, 0.9 * r), _jitter(rng, CLOTHES[rng.integers(len(CLOTHES))])),
            ("frustum", (0.0, 0.0, legs), (torso - legs, 0.95 * r, r), _jitter(rng, CLOTHES[rng.integers(len(CLOTHES))])),
            ("ellipsoid", (0.0, 0.0, height - 0.12), (0.11, 0.12), _jitter(rng, (0.80, 0.60, 0.48)))]


def bicycle_parts(rng):
    frame = _jitter(rng, CAR_PAINT[rng.integers(len(CAR_PAINT))])
    return [("box", (-0.52, 0.0, 0.0), (0.66, 0.04, 0.66), TYRE), ("box", (0.52, 0.0, 0.0), (0.66, 0.04, 0.66), TYRE),
            ("box", (0.0, 0.0, 0.62), (1.0, 0.05, 0.08), frame), ("box", (0.45, 0.0, 0.7), (0.08, 0.55, 0.3), frame),
            ("box", (-0.3, 0.0, 0.7), (0.25, 0.12, 0.22), (0.08, 0.08, 0.08))]


def add_block(b: _Builder, rng, s0: float, side: int, big: str) -> None:
    """One street block on one side (side +1 left, -1 right) starting at arc length s0.

    Parking zone [0, 30) with car / truck-or-bus / car; shoulder from 31 with cones and a barrier;
    sidewalk with a street light, a traffic sign, pedestrians and a bicycle; terrain with trees, a hedge
    and a fence. Parked vehicles face the traffic direction of their side.
    """
    face = 0.0 if side < 0 else np.pi  # traffic on the left side drives towards -s

    def u(lo: float, hi: float | None = None) -> float:
        """Arc length of block-local position lo, or of a uniform draw in [lo, hi)."""
        return s0 + (lo if hi is None else rng.uniform(lo, hi))

    strip = side * (ROAD_HALF + KERB_D) / 2
    # parking zone: car, truck or bus, car
    ln, wd = rng.uniform(4.0, 4.8), rng.uniform(1.75, 1.9)
    b.add("car", u(1.0, 1.8) + ln / 2, strip, 0.0, face, car_parts(rng, ln, wd))
    if big == "bus":
        ln = rng.uniform(11.0, 12.3)
        b.add("bus", u(8.0, 8.3) + ln / 2, side * 5.1, 0.0, face, bus_parts(rng, ln))
    else:
        ln = rng.uniform(6.5, 9.0)
        b.add("truck", u(8.0, 8.3) + ln / 2, side * 5.1, 0.0, face, truck_parts(rng, ln))
    if rng.random() < 0.8:
        ln, wd = rng.uniform(4.0, 4.8), rng.uniform(1.75, 1.9)
        b.add("car", u(22.5, 23.0) + ln / 2, strip, 0.0, face, car_parts(rng, ln, wd))
    # shoulder: a line of cones, then a barrier
    cone = _jitter(rng, (1.0, 0.42, 0.05), 0.05)
    for k in range(4):
        b.add("traffic_cone", u(31.0 + 2.0 * k), side * 4.25, 0.0, 0.0, [("frustum", (0, 0, 0), (0.7, 0.17, 0.025), cone)])
    bl = rng.uniform(2.5, 3.5)
    b.add("barrier", u(39.5, 40.5) + bl / 2, side * 5.6, 0.0, 0.0,
          [("box", (0, 0, 0), (bl, 0.45, rng.uniform(0.9, 1.1)), (0.92, 0.92, 0.90))])
    # sidewalk: street light, traffic sign (plate faces the traffic of its side), pedestrians, bicycle
    pole = (0.45, 0.47, 0.50)
    b.add("pole", u(29.5, 30.5), side * 6.9, KERB_H, 0.0,
          [("frustum", (0, 0, 0), (rng.uniform(6.0, 8.0), 0.1, 0.07), pole)])
    ss = u(48.5, 49.0)
    sh = rng.uniform(2.5, 2.8)
    b.add("pole", ss, side * 6.9, KERB_H, 0.0, [("frustum", (0, 0, 0), (sh, 0.035, 0.035), pole)])
    plate = _jitter(rng, SIGN[rng.integers(len(SIGN))], 0.05)
    b.add("traffic_sign", ss + side * 0.06, side * 6.9, KERB_H + sh - 0.72, 0.0,
          [("box", (0, 0, 0), (0.04, 0.7, 0.7), plate)])
    for lo, hi in ((10.0, 14.0), (34.0, 37.0), (44.0, 46.5)):
        b.add("pedestrian", u(lo, hi), side * rng.uniform(7.5, 8.9), KERB_H, rng.uniform(-np.pi, np.pi),
              pedestrian_parts(rng, rng.uniform(1.6, 1.9)))
    b.add("bicycle", u(19.0, 21.0), side * 7.0, KERB_H, rng.choice([0.0, np.pi]), bicycle_parts(rng))
    # terrain: two trees, a hedge, a fence
    for lo, hi in ((8.0, 12.0), (33.0, 37.0)):
        ts, td = u(lo, hi), side * rng.uniform(11.5, 12.5)
        trunk_h, r, rz = rng.uniform(2.0, 3.2), rng.uniform(1.5, 2.2), rng.uniform(1.7, 2.8)
        b.add("trunk", ts, td, KERB_H, 0.0, [("frustum", (0, 0, 0), (trunk_h + 0.3 * rz, rng.uniform(0.15, 0.25), 0.12),
                                              _jitter(rng, (0.38, 0.26, 0.15)))])
        b.add("vegetation", ts, td, KERB_H + trunk_h + 0.8 * rz, 0.0,
              [("ellipsoid", (0, 0, 0), (r, rz), _jitter(rng, (0.16, 0.40, 0.12), 0.15))])
    hl = rng.uniform(3.0, 6.0)
    b.add("vegetation", u(18.0, 19.0) + hl / 2, side * 10.5, KERB_H, 0.0,
          [("box", (0, 0, 0), (hl, 1.0, rng.uniform(0.8, 1.4)), _jitter(rng, (0.14, 0.34, 0.10), 0.15))])
    b.add("fence", u(43.5, 44.0) + 2.5, side * 9.7, KERB_H, 0.0,
          [("box", (0, 0, 0), (5.0, 0.06, 1.3), _jitter(rng, (0.52, 0.42, 0.30)))])
    # opposite-lane car, stopped (left side only: never in the ego lane)
    if side > 0 and rng.random() < 0.25:
        ln, wd = rng.uniform(4.0, 4.8), rng.uniform(1.75, 1.9)
        b.add("car", u(11.0, 14.0), -EGO_D, 0.0, np.pi, car_parts(rng, ln, wd))


def add_buildings(b: _Builder, rng, s_min: float, s_max: float, side: int) -> None:
    """A row of box buildings (5-25 m tall, 8-16 m deep) with 2-8 m gaps, facing the road."""
    s = s_min + rng.uniform(0.0, 6.0)
    while s < s_max:
        ln, depth, h = rng.uniform(10.0, 30.0), rng.uniform(8.0, 16.0), rng.uniform(5.0, 25.0)
        front = BUILDING_D + rng.uniform(0.0, 1.5)
        color = _jitter(rng, FACADE[rng.integers(len(FACADE))], 0.06)
        b.add("building", s + ln / 2, side * (front + depth / 2), 0.0, 0.0, [("box", (0, 0, 0), (ln, depth, h), color)])
        s += ln + rng.uniform(2.0, 8.0)


def build_scene(seed: int, s_min: float, s_max: float, radius: float) -> Scene:
    """Deterministic street covering road arc lengths [s_min, s_max] (objects may extend a block beyond)."""
    road = Road(radius)
    rng = np.random.default_rng([seed, 7])
    b = _Builder(road)
    parking = {}
    for side, offset in ((-1, 0.0), (1, BLOCK / 2)):
        s, k, zones = s_min - BLOCK + offset, 0, []
        while s < s_max:
            length = rng.uniform(48.0, 52.0)
            add_block(b, rng, s, side, "bus" if side > 0 and k % 3 == 2 else "truck")
            zones.append((s + PARKING[0], s + PARKING[1]))
            s, k = s + length, k + 1
        parking[side] = np.array(zones).reshape(-1, 2)
    for side in (-1, 1):
        add_buildings(b, rng, s_min - BLOCK, s_max + BLOCK, side)
    return Scene(road, b.build(), b.instances, parking)

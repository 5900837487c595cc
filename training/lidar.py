"""Procedural street scenes scanned by a simulated spinning 64-beam LiDAR (HDL-64E geometry).

The outdoor counterpart of synth.py (rooms) and depthcam.py (the Kinect): a street (sloped
heightfield ground, road, kerbs and sidewalks, building facades with recesses and balconies,
parked cars, poles and signs, trees, bushes, fences, clutter) built from simple primitives as
triangle meshes (meshes.py), ray cast with Open3D's Embree `RaycastingScene` from poses along a
driving trajectory, with the HDL-64E's beam layout and a range-noise / dropout model.
Coordinates of a scan are the sensor's own (x forward, y left, z up). DATA.md ("Outdoor") says
what is modelled and what is not.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from scipy import ndimage
from scipy.spatial import cKDTree

from .meshes import MeshBuilder, _rotz

# ----------------------------------------------------------------------------- sensor


@dataclass
class Lidar:
    """A spinning 64-beam sensor with the Velodyne HDL-64E's geometry and a noise model."""

    # two blocks of 32 lasers, as the HDL-64E: the upper block +2 to -8.33 deg (1/3 deg apart),
    # the lower block -8.83 to -24.8 deg (about 1/2 deg apart)
    upper: tuple[float, float] = (2.0, -8.33)
    lower: tuple[float, float] = (-8.83, -24.8)
    beams_per_block: int = 32
    azimuth_step_deg: float = 0.09  # 4000 columns a revolution
    elevation_jitter_deg: float = 0.02  # fixed per-laser calibration error (per sensor)
    sweep_s: float = 0.1  # 10 Hz
    # share of the sweep's motion left in the scan (0: fully de-skewed, 1: raw as KITTI's)
    motion_distortion: float = 0.25
    range_sigma: float = 0.02  # metres, per return (HDL-64E: < 2 cm)
    range_min: float = 2.5  # returns off the ego vehicle are dropped
    range_fade: tuple[float, float] = (65.0, 80.0)  # returns fade out between these, none beyond
    dropout: tuple[float, float] = (0.01, 0.05)  # random missing returns (per sensor, uniform)
    grazing_deg: tuple[float, float] = (78.0, 88.0)  # dropout ramps between these incidence angles

    @property
    def elevations_deg(self) -> np.ndarray:
        n = self.beams_per_block
        return np.concatenate([np.linspace(*self.upper, n), np.linspace(*self.lower, n)])

    @property
    def columns(self) -> int:
        return round(360.0 / self.azimuth_step_deg)


def _wiggle(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    """Smooth noise of `n` samples varying over about `scale` samples, zero mean, unit std
    (meshes.smooth_noise keeps the mean its few smoothed samples happen to have)."""
    w = ndimage.gaussian_filter1d(rng.normal(size=n), scale, mode="reflect")
    return (w - w.mean()) / (w.std() + 1e-12)


# ----------------------------------------------------------------------------- scene


@dataclass
class Ground:
    """A heightfield z = g(x, y) on a 1 m grid: a plane of random slope plus smooth undulation."""

    origin: np.ndarray  # [2] xy of grid cell (0, 0)
    cell: float
    heights: np.ndarray  # [nx, ny]

    def height(self, x, y) -> np.ndarray:
        i = (np.asarray(x) - self.origin[0]) / self.cell
        j = (np.asarray(y) - self.origin[1]) / self.cell
        return ndimage.map_coordinates(
            self.heights, [np.atleast_1d(i), np.atleast_1d(j)], order=1, mode="nearest"
        )

    def gradient(self, x, y, h: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        gx = (self.height(x + h, y) - self.height(x - h, y)) / (2 * h)
        gy = (self.height(x, y + h) - self.height(x, y - h)) / (2 * h)
        return gx, gy


@dataclass
class Street:
    """A street scene: objects for ray casting, the centreline the car drives along, the ground."""

    objects: list[tuple[np.ndarray, np.ndarray, float]]  # vertices, triangles, pass-through share
    centre: np.ndarray  # [K, 2] centreline samples every `step` metres
    heading: np.ndarray  # [K] centreline heading (rad)
    step: float
    road_half: float  # half the road's width (kerb to kerb)
    ground: Ground
    raycaster: o3d.t.geometry.RaycastingScene = field(init=False, repr=False)
    passes: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.raycaster = o3d.t.geometry.RaycastingScene(nthreads=1)
        for v, f, _ in self.objects:
            self.raycaster.add_triangles(v.astype(np.float32), f.astype(np.uint32))
        self.passes = np.array([p for _, _, p in self.objects] + [0.0], dtype=np.float32)

    @property
    def length(self) -> float:
        return (len(self.centre) - 1) * self.step

    def frame_at(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline point [n, 2], tangent [n, 2] and left normal [n, 2] at arc lengths s."""
        s = np.clip(np.atleast_1d(s) / self.step, 0, len(self.centre) - 1)
        p = np.column_stack([np.interp(s, np.arange(len(self.centre)), self.centre[:, k]) for k in range(2)])
        th = np.interp(s, np.arange(len(self.heading)), self.heading)
        tan = np.column_stack([np.cos(th), np.sin(th)])
        return p, tan, np.column_stack([-tan[:, 1], tan[:, 0]])

    @property
    def n_triangles(self) -> int:
        return int(sum(len(f) for _, f, _ in self.objects))


def _centreline(rng, length: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    """A street's centreline: straight stretches, gentle bends and, in half the streets, a turn of
    60-100 degrees as at a junction."""
    n = int(length / step) + 1
    kappa = _wiggle(rng, n, 40.0 / step) * rng.uniform(0.0, 0.004)
    if rng.random() < 0.5:
        turn = np.deg2rad(rng.uniform(60, 100)) * rng.choice([-1, 1])
        arc = rng.uniform(18, 35)  # metres: radius 10-33 m
        s0 = rng.uniform(0.35, 0.65) * length
        s = np.arange(n) * step
        kappa = kappa + np.where(np.abs(s - s0) < arc / 2, turn / arc, 0.0)
    heading = rng.uniform(-np.pi, np.pi) + np.concatenate([[0.0], np.cumsum(kappa[:-1]) * step])
    xy = np.concatenate(
        [[[0.0, 0.0]], np.cumsum(np.column_stack([np.cos(heading), np.sin(heading)])[:-1] * step, 0)]
    )
    return xy, heading


def _ground(rng, centre: np.ndarray, margin: float = 90.0) -> Ground:
    lo, hi = centre.min(0) - margin, centre.max(0) + margin
    cell = 1.0
    nx, ny = (np.ceil((hi - lo) / cell).astype(int) + 1).tolist()
    gx, gy = np.meshgrid(np.arange(nx) * cell, np.arange(ny) * cell, indexing="ij")
    slope = rng.uniform(0, 0.05) * np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a)])
    undulation = ndimage.gaussian_filter(rng.normal(size=(nx, ny)), 25.0 / cell, mode="reflect")
    undulation *= rng.uniform(0.2, 1.0) / (undulation.std() + 1e-12)
    bumps = ndimage.gaussian_filter(rng.normal(size=(nx, ny)), 2.0, mode="reflect")
    bumps *= 0.03 / (bumps.std() + 1e-12)
    return Ground(lo, cell, slope[0] * gx + slope[1] * gy + undulation + bumps)


def _ground_mesh(mb: MeshBuilder, g: Ground) -> None:
    nx, ny = g.heights.shape
    gx, gy = np.meshgrid(
        np.arange(nx) * g.cell + g.origin[0], np.arange(ny) * g.cell + g.origin[1], indexing="ij"
    )
    v = np.column_stack([gx.ravel(), gy.ravel(), g.heights.ravel()])
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    mb._parts.append((v, f))
    mb.end_object()


class _Placer:
    """Places objects in street coordinates (s along the centreline, d to its left) and keeps
    them off the road: a footprint must stay `clearance` metres from every centreline sample,
    which also holds at bends, where another stretch of the street comes close."""

    def __init__(self, street_centre: np.ndarray, heading: np.ndarray, step: float, ground: Ground):
        self.centre, self.heading, self.step, self.ground = street_centre, heading, step, ground
        self.tree = cKDTree(street_centre)
        self.footprints: list[tuple[np.ndarray, float]] = []  # (centre xy, radius) of solid things

    def at(self, s: float, d: float) -> tuple[np.ndarray, float]:
        """World xy and the street's heading at (s, d)."""
        k = np.clip(s / self.step, 0, len(self.centre) - 1)
        i = int(k)
        j = min(i + 1, len(self.centre) - 1)
        p = self.centre[i] + (k - i) * (self.centre[j] - self.centre[i])
        th = self.heading[i] + (k - i) * (self.heading[j] - self.heading[i])
        return p + d * np.array([-np.sin(th), np.cos(th)]), th

    def clear(self, xy: np.ndarray, size: tuple[float, float], yaw: float, clearance: float) -> bool:
        c, s = np.cos(yaw), np.sin(yaw)
        u = np.linspace(-0.5, 0.5, 5)
        corners = np.array([[a * size[0], b * size[1]] for a in u for b in (-0.5, 0.5)])
        world = xy + corners @ np.array([[c, s], [-s, c]])
        dist, _ = self.tree.query(world)
        if dist.min() < clearance:
            return False
        r = 0.5 * np.hypot(*size)
        return all(np.linalg.norm(xy - q) > r + rq for q, rq in self.footprints)

    def take(self, xy: np.ndarray, size: tuple[float, float]) -> None:
        self.footprints.append((np.asarray(xy, float), 0.5 * float(np.hypot(*size))))

    def z(self, xy) -> float:
        return float(self.ground.height(xy[0], xy[1])[0])


def _local(xy, yaw, z0):
    """Maps local (u along, v outwards/left, w up) offsets to world points."""
    r = _rotz(yaw)

    def to(u, v, w):
        return np.array([xy[0], xy[1], z0]) + r @ np.array([u, v, w])

    return to, r


def _building(mb, rng, pl: _Placer, s: float, d: float, side: int, width: float, yaw: float) -> None:
    """A building whose facade faces the street: a main block with its ground floor and windows
    set back between piers, a cornice, and sometimes balconies and a doorway recess."""
    xy, _ = pl.at(s, d)
    depth, height = rng.uniform(8, 15), rng.uniform(4, 22)
    z0 = pl.z(xy) - 0.5  # the block's foot is buried, so a slope never shows a gap under it
    to, _ = _local(xy, yaw, z0)
    recess = rng.uniform(0.2, 0.7)
    # main block, its facade `recess` behind the front (v = 0 is the front line, +v away from the street)
    mb.box(to(0, side * (recess + depth / 2), (height + 0.5) / 2), (width, depth, height + 0.5), yaw)
    pier_w, bay = rng.uniform(0.3, 0.9), rng.uniform(2.2, 4.5)
    n_bays = max(1, int(width / bay))
    for k in range(n_bays + 1):
        u = -width / 2 + k * width / n_bays
        mb.box(to(u, side * recess / 2, (height + 0.5) / 2), (pier_w, recess, height + 0.5), yaw)
    floor_h = rng.uniform(2.8, 3.6)
    floors = max(1, int(height / floor_h))
    if rng.random() < 0.7:  # floor bands (slabs showing between the piers)
        for f in range(1, floors):
            mb.box(to(0, side * recess * 0.6, 0.5 + f * floor_h), (width, recess * 0.8, 0.25), yaw)
    mb.box(to(0, -side * 0.15, height + 0.5 + 0.2), (width + 0.4, 0.6, 0.4), yaw)  # cornice
    if floors > 1 and rng.random() < 0.4:  # balconies
        for f in range(1, floors):
            for k in range(n_bays):
                if rng.random() < 0.5:
                    u = -width / 2 + (k + 0.5) * width / n_bays
                    mb.box(to(u, -side * 0.6, 0.5 + f * floor_h), (bay * 0.7, 1.2, 0.15), yaw)
                    mb.box(to(u, -side * 1.15, 1.0 + f * floor_h), (bay * 0.7, 0.08, 1.0), yaw)
    if rng.random() < 0.5:  # steps to a door
        mb.box(to(rng.uniform(-width / 3, width / 3), -side * 0.4, 0.5 + 0.15), (2.0, 0.8, 0.3), yaw)
    mb.end_object()


def _car(mb, rng, xy, yaw, z0) -> None:
    length, width, height = rng.uniform(3.8, 4.9), rng.uniform(1.65, 1.9), rng.uniform(1.4, 1.7)
    if rng.random() < 0.12:  # a van
        length, height = rng.uniform(4.8, 6.0), rng.uniform(1.9, 2.5)
    to, r = _local(xy, yaw, z0)
    body_h = height * rng.uniform(0.45, 0.55)
    mb.box(to(0, 0, 0.3 + body_h / 2), (length, width, body_h), yaw)
    cab_l = length * rng.uniform(0.45, 0.85)
    mb.box(to(rng.uniform(-0.3, 0.1) * length * 0.3, 0, 0.3 + body_h + (height - 0.3 - body_h) / 2),
           (cab_l, width * 0.9, height - 0.3 - body_h), yaw)  # fmt: skip
    wheel = r @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)  # cylinder axis along v
    for u in (-0.33, 0.33):
        for v in (-0.5, 0.5):
            mb.cylinder(to(u * length, v * (width - 0.1), 0.33), 0.33, 0.22, res=10, rot=wheel)
    mb.end_object()


def _tree(mb, rng, xy, z0) -> None:
    trunk_h, trunk_r = rng.uniform(1.8, 4.0), rng.uniform(0.12, 0.3)
    mb.cylinder([xy[0], xy[1], z0 + trunk_h / 2], trunk_r, trunk_h, res=8)
    mb.end_object()
    rad = np.array([rng.uniform(1.5, 3.5)] * 2 + [rng.uniform(1.5, 4.0)])
    c = np.array([xy[0], xy[1], z0 + trunk_h + rad[2] * 0.7])
    for _ in range(int(rng.integers(2, 5))):  # a canopy of overlapping lumpy blobs
        _blob(mb, rng, c + rng.normal(0, 0.4, 3) * rad, rad * rng.uniform(0.6, 0.9, 3))
    mb.end_object(absorb=rng.uniform(0.2, 0.5))  # share of rays passing through the foliage


def _blob(mb, rng, centre, radii) -> None:
    m = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=8)
    v = np.asarray(m.vertices)
    v = v * np.asarray(radii) * (1 + 0.2 * rng.standard_normal((len(v), 1)))
    mb._parts.append((v + np.asarray(centre), np.asarray(m.triangles)))


def _fence(mb, rng, pl: _Placer, s0: float, s1: float, d: float, side: int) -> None:
    solid = rng.random() < 0.4
    h = rng.uniform(0.5, 1.3) if solid else rng.uniform(0.9, 1.8)
    ds = 2.0 if solid else rng.uniform(1.8, 3.0)
    for s in np.arange(s0, s1, ds):
        xy, yaw = pl.at(s + ds / 2, d)
        if not pl.clear(xy, (ds, 0.3), yaw, abs(d) - 0.5):
            continue
        z0 = pl.z(xy)
        to, _ = _local(xy, yaw, z0)
        if solid:
            mb.box(to(0, 0, h / 2 - 0.2), (ds + 0.02, 0.2, h + 0.4), yaw)
        else:
            mb.box(to(-ds / 2, 0, h / 2), (0.08, 0.08, h), yaw)
            for w in (0.25, 0.6) if h < 1.2 else (0.3, h * 0.55, h - 0.1):
                mb.box(to(0, 0, w), (ds, 0.04, 0.06), yaw)
    mb.end_object()


def _clutter(mb, rng, xy, yaw, z0) -> None:
    to, _ = _local(xy, yaw, z0)
    kind = rng.choice(["bin", "bench", "bollard", "box", "hydrant", "sign", "planter"])
    if kind == "bin":
        mb.box(to(0, 0, 0.5), (0.6, 0.7, 1.0), yaw)
    elif kind == "bench":
        mb.box(to(0, 0, 0.45), (1.8, 0.45, 0.06), yaw)
        mb.box(to(0, 0.2, 0.75), (1.8, 0.05, 0.4), yaw)
        for u in (-0.8, 0.8):
            mb.box(to(u, 0, 0.22), (0.06, 0.4, 0.44), yaw)
    elif kind == "bollard":
        for u in np.arange(int(rng.integers(1, 5))) * 1.5:
            mb.cylinder(to(u, 0, 0.45), 0.1, 0.9, res=8)
    elif kind == "box":
        mb.box(to(0, 0, 0.4), rng.uniform(0.5, 1.2, 3) * [1, 1, 0.8], yaw + rng.uniform(-0.5, 0.5))
    elif kind == "hydrant":
        mb.cylinder(to(0, 0, 0.35), 0.12, 0.7, res=8)
    elif kind == "sign":
        mb.cylinder(to(0, 0, 1.3), 0.04, 2.6, res=6)
        mb.box(to(0, 0, 2.4), (0.7, 0.05, 0.7), yaw + rng.uniform(-1.5, 1.5))
    else:
        mb.box(to(0, 0, 0.35), (1.2, 1.2, 0.7), yaw)
        _blob(mb, rng, to(0, 0, 1.0), (0.6, 0.6, 0.4))
    mb.end_object()


def make_street(rng: np.random.Generator, length: float = 300.0, clutter: float = 1.0) -> Street:
    """A street scene `length` metres long (see the module docstring)."""
    step = 0.5
    centre, heading = _centreline(rng, length, step)
    ground = _ground(rng, centre)
    mb = MeshBuilder()
    _ground_mesh(mb, ground)
    pl = _Placer(centre, heading, step, ground)
    lanes = int(rng.choice([1, 2, 2, 3]))
    road_half = lanes * rng.uniform(3.0, 3.6) / 2 + rng.uniform(1.8, 2.4)  # lanes + parking strips
    kerb = rng.uniform(0.1, 0.2)
    for side in (-1, 1):
        walk = rng.uniform(1.5, 4.5)
        # sidewalk slabs (their front face is the kerb)
        for s in np.arange(0, length, 1.5):
            xy, yaw = pl.at(s + 0.75, side * (road_half + walk / 2))
            if pl.tree.query(xy)[0] < road_half + walk / 2 - 0.3:
                continue
            z = pl.z(xy)
            mb.box([xy[0], xy[1], z + kerb / 2 - 0.2], (1.55, walk, kerb + 0.4), yaw)
        mb.end_object()
        front = road_half + walk  # where the plots begin
        # buildings along the frontage, with gaps (alleys, open plots)
        s = rng.uniform(-5, 5)
        while s < length:
            if rng.random() < 0.15:  # an open plot: trees and bushes only
                gap = rng.uniform(12, 35)
                for _ in range(int(rng.integers(1, 5) * clutter)):
                    xy, _ = pl.at(s + rng.uniform(0, gap), side * (front + rng.uniform(2, 15)))
                    if pl.clear(xy, (3, 3), 0, front):
                        pl.take(xy, (3, 3))
                        if rng.random() < 0.6:
                            _tree(mb, rng, xy, pl.z(xy))
                        else:
                            _blob(
                                mb,
                                rng,
                                [xy[0], xy[1], pl.z(xy) + 0.5],
                                rng.uniform(0.6, 1.5, 3) * [1, 1, 0.6],
                            )
                            mb.end_object(absorb=0.15)
                s += gap
                continue
            width = rng.uniform(8, 30)
            setback = rng.uniform(0, 5) if rng.random() < 0.6 else 0.0
            xy, yaw = pl.at(s + width / 2, side * (front + setback))
            d_off = side * (front + setback)
            if pl.clear(
                xy + side * 7 * np.array([-np.sin(yaw), np.cos(yaw)]), (width, 14), yaw, front + setback - 0.3
            ):
                _building(mb, rng, pl, s + width / 2, d_off, side, width, yaw)
                if setback > 1.5:  # a front yard: fence, bushes
                    if rng.random() < 0.6:
                        _fence(mb, rng, pl, s, s + width, side * (front + 0.3), side)
                    for _ in range(int(rng.integers(0, 4))):
                        bxy, _ = pl.at(
                            s + rng.uniform(1, width - 1), side * (front + rng.uniform(0.8, setback - 0.5))
                        )
                        _blob(
                            mb, rng, [bxy[0], bxy[1], pl.z(bxy) + 0.4], rng.uniform(0.5, 1.2, 3) * [1, 1, 0.7]
                        )
                        mb.end_object(absorb=0.15)
            s += width + (rng.uniform(2, 8) if rng.random() < 0.3 else rng.uniform(0, 0.5))
        # parked cars in the parking strip
        density = rng.uniform(0.2, 0.8)
        s = rng.uniform(0, 6)
        while s < length:
            if rng.random() < density:
                xy, yaw = pl.at(s, side * (road_half - 1.1))
                if pl.clear(xy, (5, 2), yaw, road_half - 2.1):
                    _car(
                        mb,
                        rng,
                        xy,
                        yaw + (np.pi if rng.random() < 0.5 else 0.0) + rng.normal(0, 0.03),
                        pl.z(xy),
                    )
                    pl.take(xy, (4.5, 1.8))
            s += rng.uniform(5.5, 9.0)
        # street furniture on the sidewalk: poles with lamps, trees, clutter
        tree_every = rng.uniform(6, 15) if rng.random() < 0.6 else np.inf
        s = rng.uniform(0, 10)
        while s < length:
            xy, yaw = pl.at(s, side * (road_half + 0.6))
            if pl.clear(xy, (0.5, 0.5), yaw, road_half + 0.3):
                pl.take(xy, (0.5, 0.5))
                z0 = pl.z(xy) + kerb
                h = rng.uniform(5, 9)
                mb.cylinder([xy[0], xy[1], z0 + h / 2], rng.uniform(0.07, 0.15), h, res=8)
                if rng.random() < 0.7:
                    to, _ = _local(xy, yaw, z0)
                    mb.box(to(0, -side * 0.8, h - 0.2), (0.15, 1.8, 0.15), yaw)
                mb.end_object()
            s += rng.uniform(15, 40)
        s = rng.uniform(0, 8)
        while s < length and np.isfinite(tree_every):
            xy, _ = pl.at(s, side * (road_half + min(1.2, walk / 2)))
            if pl.clear(xy, (1.0, 1.0), 0, road_half + 0.5):
                pl.take(xy, (1.0, 1.0))
                _tree(mb, rng, xy, pl.z(xy) + kerb)
            s += tree_every * rng.uniform(0.8, 1.2)
        for _ in range(int(rng.poisson(length / 12 * clutter))):
            s = rng.uniform(0, length)
            xy, yaw = pl.at(s, side * (road_half + rng.uniform(0.5, walk - 0.3)))
            if pl.clear(xy, (1.5, 1.0), yaw, road_half + 0.3):
                pl.take(xy, (1.5, 1.0))
                _clutter(mb, rng, xy, yaw, pl.z(xy) + kerb)
    return Street(mb.objects, centre, heading, step, road_half, ground)


# ----------------------------------------------------------------------------- trajectory


@dataclass
class Drive:
    """A drive along a street at urban speeds: poses at any time (sensor-to-world 4x4)."""

    street: Street
    times: np.ndarray  # [T] s, 100 Hz
    s: np.ndarray  # [T] arc length along the centreline
    d: np.ndarray  # [T] lateral offset (left of the centreline)
    jitter: np.ndarray  # [T, 4]: yaw, pitch, roll (rad), height (m) of the car's own motion
    sensor_height: float = 1.73

    def poses(self, t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, np.float64))
        s = np.interp(t, self.times, self.s)
        d = np.interp(t, self.times, self.d)
        jit = np.column_stack([np.interp(t, self.times, self.jitter[:, k]) for k in range(4)])
        p, tan, nrm = self.street.frame_at(s)
        xy = p + d[:, None] * nrm
        ds = np.gradient(self.s, self.times)
        dd = np.gradient(self.d, self.times)
        crab = np.arctan2(np.interp(t, self.times, dd), np.maximum(np.interp(t, self.times, ds), 0.5))
        yaw = np.arctan2(tan[:, 1], tan[:, 0]) + crab + jit[:, 0]
        g = self.street.ground
        gx, gy = g.gradient(xy[:, 0], xy[:, 1])
        fwd = gx * np.cos(yaw) + gy * np.sin(yaw)
        left = -gx * np.sin(yaw) + gy * np.cos(yaw)
        pitch, roll = -np.arctan(fwd) + jit[:, 1], np.arctan(left) + jit[:, 2]
        out = np.tile(np.eye(4), (len(t), 1, 1))
        cy, sy, cp, sp, cr, sr = (
            np.cos(yaw),
            np.sin(yaw),
            np.cos(pitch),
            np.sin(pitch),
            np.cos(roll),
            np.sin(roll),
        )
        out[:, 0, :3] = np.column_stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr])
        out[:, 1, :3] = np.column_stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr])
        out[:, 2, :3] = np.column_stack([-sp, cp * sr, cp * cr])
        out[:, :2, 3] = xy
        out[:, 2, 3] = g.height(xy[:, 0], xy[:, 1]) + self.sensor_height + jit[:, 3]
        return out


def make_drive(
    street: Street, rng: np.random.Generator, speed: tuple[float, float], margin: float = 15.0
) -> Drive:
    """Drive in the right-hand lane from `margin` metres into the street to `margin` before its
    end, at a speed drawn from `speed` (m/s) that varies by +-30% along the way (slowing near
    stops), with a weaving lane position, occasional lane changes and the car's pitch, roll
    and bounce."""
    v0 = rng.uniform(*speed)
    dt = 0.01
    n_max = int((street.length / max(speed[0] * 0.5, 0.5)) / dt)
    vel = v0 * (1 + 0.3 * _wiggle(rng, n_max, 400))
    vel = np.clip(vel, max(0.2, 0.15 * v0), None)
    s = margin + np.concatenate([[0.0], np.cumsum(vel[:-1] * dt)])
    n = int(np.searchsorted(s, street.length - margin))
    s = s[:n]
    lane = street.road_half - rng.uniform(2.6, 3.6)  # the right-hand driving lane (d < 0)
    d = -lane + 0.25 * _wiggle(rng, n, 300)
    if rng.random() < 0.4 and lane > 2.5:  # a lane change
        k = int(rng.integers(n // 4, 3 * n // 4))
        ramp = np.clip((np.arange(n) - k) / 300.0, 0, 1)
        d = d + ramp * rng.uniform(1.5, min(3.2, 2 * lane - 1.0))
    jitter = np.column_stack(
        [
            np.deg2rad(0.3) * _wiggle(rng, n, 50),
            np.deg2rad(0.3) * _wiggle(rng, n, 30),
            np.deg2rad(0.3) * _wiggle(rng, n, 30),
            0.02 * _wiggle(rng, n, 20),
        ]
    )
    return Drive(street, np.arange(n) * dt, s, d, jitter)


# ----------------------------------------------------------------------------- scanning


def scan(
    street: Street, drive: Drive, t: float, lidar: Lidar, rng: np.random.Generator, noise: float = 1.0
) -> np.ndarray:
    """One sweep centred at time t: points [N, 3] float32 in the sensor's frame at t.

    Each column of rays leaves from the pose at its own time within the sweep (scaled by
    `motion_distortion`), and its returns are reported in the sensor's frame at that time, as a
    spinning sensor's driver reports them; the sweep starts and ends behind the car."""
    elev = np.deg2rad(
        lidar.elevations_deg + rng.normal(0, lidar.elevation_jitter_deg, lidar.beams_per_block * 2)
    )
    ncol = lidar.columns
    az = np.pi + 2 * np.pi * (np.arange(ncol) + rng.uniform()) / ncol
    dirs = np.stack(
        [
            np.cos(elev)[:, None] * np.cos(az)[None],
            np.cos(elev)[:, None] * np.sin(az)[None],
            np.broadcast_to(np.sin(elev)[:, None], (len(elev), ncol)),
        ],
        -1,
    )  # fmt: skip  [B, C, 3], sensor frame
    tau = (np.arange(ncol) / ncol - 0.5) * lidar.sweep_s * lidar.motion_distortion
    poses = drive.poses(t + tau)  # [C, 4, 4]
    world = np.einsum("cij,bcj->bci", poses[:, :3, :3], dirs)
    origin = np.broadcast_to(poses[None, :, :3, 3], world.shape)
    rays = np.concatenate([origin, world], -1).reshape(-1, 6).astype(np.float32)
    ans = street.raycaster.cast_rays(o3d.core.Tensor(rays), nthreads=1)
    r = ans["t_hit"].numpy().astype(np.float64)
    gid = ans["geometry_ids"].numpy().astype(np.int64)
    nrm = ans["primitive_normals"].numpy()
    hit = np.isfinite(r)
    gid = np.where(hit, gid, len(street.passes) - 1)
    # foliage lets a share of the rays through: they go on to what lies behind
    through = hit & (rng.random(len(r)) < street.passes[gid])
    if through.any():
        idx = np.flatnonzero(through)
        again = rays[idx].copy()
        again[:, :3] += again[:, 3:] * (r[idx, None] + 0.05).astype(np.float32)
        a2 = street.raycaster.cast_rays(o3d.core.Tensor(again), nthreads=1)
        r2 = a2["t_hit"].numpy()
        r[idx] = r[idx] + 0.05 + r2
        nrm[idx] = a2["primitive_normals"].numpy()
        hit[idx] = np.isfinite(r2)
    keep = hit & (r > lidar.range_min)
    cos_inc = np.abs((nrm * rays[:, 3:]).sum(-1))
    lo, hi = np.cos(np.deg2rad(lidar.grazing_deg[0])), np.cos(np.deg2rad(lidar.grazing_deg[1]))
    u = rng.random(len(r))
    keep &= u >= np.clip((lo - cos_inc) / (lo - hi), 0, 1) * min(1.0, noise)
    fade = np.clip(
        (np.where(hit, r, 1e9) - lidar.range_fade[0]) / (lidar.range_fade[1] - lidar.range_fade[0]), 0, 1
    )
    keep &= rng.random(len(r)) >= fade
    keep &= rng.random(len(r)) >= rng.uniform(*lidar.dropout) * noise
    rng_noisy = r + rng.normal(0, lidar.range_sigma * noise, len(r))
    pts = dirs.reshape(-1, 3) * rng_noisy[:, None]
    return pts[keep].astype(np.float32)

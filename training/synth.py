"""Procedural indoor scenes and hand-held-like camera trajectories through them.

No real training set is reachable from this project, so DetarNet is trained on rooms built
here: triangle meshes (walls, furniture, clutter, bumpy cloth; meshes.py builds them) and the
2-D free space a camera may stand in, plus hand-held-like trajectories through that space.
depthcam.py's simulated Kinect renders the rooms along them, and fuses the frames into
3DMatch-style fragments. See DATA.md for the knobs and the measured statistics.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from scipy import ndimage
from scipy.interpolate import CubicSpline

from .meshes import MeshBuilder, _rotz, axis_angle, random_rotation, smooth_noise

# ----------------------------------------------------------------------------- scenes


@dataclass
class Scene:
    """A room: objects for ray casting, plus the 2-D free space the camera may move in."""

    objects: list[tuple[np.ndarray, np.ndarray, float]]
    size: tuple[float, float, float]  # width (x), depth (y), height (z)
    free: np.ndarray  # bool grid [nx, ny], camera may stand here
    cell: float
    anchors: np.ndarray | None = None  # [K,3] centres of furniture the camera likes to look at
    raycaster: o3d.t.geometry.RaycastingScene = field(init=False, repr=False)
    absorb: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.raycaster = o3d.t.geometry.RaycastingScene(nthreads=1)
        ab = []
        for v, f, a in self.objects:
            self.raycaster.add_triangles(v.astype(np.float32), f.astype(np.uint32))
            ab.append(a)
        self.absorb = np.array(ab + [0.0], dtype=np.float32)  # last = INVALID_ID slot

    @property
    def n_triangles(self) -> int:
        return int(sum(len(f) for _, f, _ in self.objects))


class _Occupancy:
    """5 cm floor grid used to place furniture without overlaps and to keep the camera free."""

    def __init__(self, w: float, d: float, cell: float = 0.05) -> None:
        self.cell = cell
        self.nx, self.ny = int(np.ceil(w / cell)), int(np.ceil(d / cell))
        self.grid = np.zeros((self.nx, self.ny), dtype=bool)
        xs = (np.arange(self.nx) + 0.5) * cell
        ys = (np.arange(self.ny) + 0.5) * cell
        self.cx, self.cy = np.meshgrid(xs, ys, indexing="ij")

    def _mask(self, cx, cy, w, d, yaw, pad=0.0):
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = self.cx - cx, self.cy - cy
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        return (np.abs(lx) <= w / 2 + pad) & (np.abs(ly) <= d / 2 + pad)

    def fits(self, cx, cy, w, d, yaw, pad=0.05) -> bool:
        m = self._mask(cx, cy, w, d, yaw, pad)
        # the footprint must lie inside the room and on free cells
        r = 0.5 * np.hypot(w, d)
        if cx - r < -1 or cy - r < -1:
            return False
        return bool(m.any() and not (m & self.grid).any()) and self._inside(cx, cy, w, d, yaw)

    def _inside(self, cx, cy, w, d, yaw) -> bool:
        c, s = np.cos(yaw), np.sin(yaw)
        for sx in (-0.5, 0.5):
            for sy in (-0.5, 0.5):
                x = cx + c * sx * w - s * sy * d
                y = cy + s * sx * w + c * sy * d
                if not (0 <= x <= self.nx * self.cell and 0 <= y <= self.ny * self.cell):
                    return False
        return True

    def mark(self, cx, cy, w, d, yaw) -> None:
        self.grid |= self._mask(cx, cy, w, d, yaw)


def _clutter_on(mb: MeshBuilder, rng, cx, cy, z, w, d, yaw, n) -> None:
    """Small objects (books, cups, bottles, boxes, bowls) on a horizontal surface."""
    r = _rotz(yaw)
    for _ in range(n):
        lx, ly = rng.uniform(-0.42, 0.42) * w, rng.uniform(-0.42, 0.42) * d
        p = np.array([cx, cy, z]) + r @ np.array([lx, ly, 0.0])
        k = rng.integers(6)
        oy = yaw + rng.uniform(-0.6, 0.6)
        if k == 0:  # book / box
            s = rng.uniform([0.1, 0.1, 0.02], [0.35, 0.3, 0.12])
            mb.box(p + [0, 0, s[2] / 2], s, oy)
        elif k == 1:  # cup / bottle
            h, rad = rng.uniform(0.08, 0.3), rng.uniform(0.03, 0.06)
            mb.cylinder(p + [0, 0, h / 2], rad, h, res=12)
        elif k == 2:  # box stack
            s = rng.uniform(0.08, 0.25, size=3)
            mb.box(p + [0, 0, s[2] / 2], s, oy)
            s2 = s * rng.uniform(0.5, 0.9, size=3)
            mb.box(p + [0, 0, s[2] + s2[2] / 2], s2, oy + rng.uniform(-0.5, 0.5))
        elif k == 3:  # bowl / ball / bag
            rr = rng.uniform(0.05, 0.15, size=3)
            mb.ellipsoid(p + [0, 0, rr[2] * 0.8], rr, _rotz(oy))
        elif k == 4:  # laptop / monitor
            a, b = rng.uniform(0.3, 0.55), rng.uniform(0.2, 0.35)
            mb.box(p + [0, 0, 0.01], [a, b, 0.02], oy)
            ry = _rotz(oy)
            mb.box(
                p + ry @ [0, b / 2, b / 2],
                [a, 0.02, b],
                rot=ry @ axis_angle([1, 0, 0], rng.uniform(-0.3, 0.1)),
            )
        else:  # lamp
            h = rng.uniform(0.25, 0.5)
            mb.cylinder(p + [0, 0, 0.01], 0.08, 0.02)
            mb.cylinder(p + [0, 0, h / 2], 0.01, h, res=8)
            mb.cone(p + [0, 0, h + 0.05], rng.uniform(0.08, 0.14), 0.15)


def _furniture(mb: MeshBuilder, rng, kind: str, cx, cy, w, d, h, yaw, height_room) -> None:
    """One furniture item centred at (cx, cy) on the floor, front facing local -y."""
    r = _rotz(yaw)

    def at(lx, ly, z):
        return np.array([cx, cy, 0.0]) + r @ np.array([lx, ly, z])

    if kind == "table" or kind == "desk":
        t = rng.uniform(0.025, 0.05)
        mb.box(at(0, 0, h - t / 2), [w, d, t], yaw)
        lw = rng.uniform(0.04, 0.07)
        for sx in (-1, 1):
            for sy in (-1, 1):
                mb.box(at(sx * (w / 2 - lw), sy * (d / 2 - lw), (h - t) / 2), [lw, lw, h - t], yaw)
        if kind == "desk" and rng.random() < 0.7:  # drawer block
            mb.box(at(w / 2 - 0.25, 0, (h - t) / 2), [0.4, d * 0.9, h - t], yaw)
        mb.end_object(absorb=0.15 if rng.random() < 0.15 else 0.0)
        _clutter_on(mb, rng, *at(0, 0, h)[:2], h, w, d, yaw, rng.integers(1, 9))
        mb.end_object(absorb=0.5 if rng.random() < 0.2 else 0.0)
        # chairs around
        for _ in range(rng.integers(0, 3)):
            side = rng.choice([-1, 1])
            p = at(rng.uniform(-0.3, 0.3) * w, side * (d / 2 + 0.3), 0)
            _chair(mb, rng, p, yaw + (np.pi if side > 0 else 0.0) + rng.uniform(-0.5, 0.5))
    elif kind == "shelf":
        t = 0.02
        for sx in (-1, 1):
            mb.box(at(sx * (w / 2 - t / 2), 0, h / 2), [t, d, h], yaw)
        mb.box(at(0, d / 2 - 0.005, h / 2), [w, 0.01, h], yaw)  # back panel
        nb = max(2, int(h / rng.uniform(0.28, 0.42)))
        zs = np.linspace(0.05, h - t / 2, nb + 1)
        for z in zs:
            mb.box(at(0, 0, z), [w - 2 * t, d, t], yaw)
        mb.end_object()
        for z0, z1 in itertools.pairwise(zs):
            x = -w / 2 + t
            while x < w / 2 - t - 0.03:
                if rng.random() < 0.25:  # gap
                    x += rng.uniform(0.05, 0.3)
                    continue
                bw = rng.uniform(0.02, 0.06)
                bh = min(z1 - z0 - 0.03, rng.uniform(0.15, 0.32))
                bd = d * rng.uniform(0.6, 0.95)
                if x + bw > w / 2 - t:
                    break
                tilt = rng.uniform(-0.25, 0.0) if rng.random() < 0.1 else 0.0
                mb.box(
                    at(x + bw / 2, 0, z0 + 0.01 + bh / 2), [bw, bd, bh],
                    rot=r @ axis_angle([0, 1, 0], tilt),
                )  # fmt: skip
                x += bw + 0.002
        mb.end_object(absorb=0.1)
    elif kind == "cabinet":
        mb.box(at(0, 0, h / 2), [w, d, h], yaw)
        ndoor = max(1, int(w / 0.45))
        for i in range(ndoor):
            lx = -w / 2 + (i + 0.5) * w / ndoor
            mb.box(at(lx, -d / 2 - 0.01, h / 2), [w / ndoor - 0.01, 0.02, h - 0.04], yaw)
            mb.box(at(lx + 0.15 * w / ndoor, -d / 2 - 0.03, h * 0.6), [0.02, 0.03, 0.12], yaw)
        mb.end_object(absorb=0.2 if rng.random() < 0.2 else 0.0)
        if h < 1.2:
            _clutter_on(mb, rng, *at(0, 0, h)[:2], h, w, d, yaw, rng.integers(1, 7))
            mb.end_object()
    elif kind == "bed":
        mb.box(at(0, 0, 0.15), [w, d, 0.3], yaw)
        mb.box(at(0, d / 2 - 0.03, 0.5), [w + 0.05, 0.06, 1.0], yaw)  # headboard
        mb.end_object()
        noise = smooth_noise(rng, (40, 60), 3)

        def blanket(s, t, noise=noise):
            i = np.clip((s * 39).astype(int), 0, 39)
            j = np.clip((t * 59).astype(int), 0, 59)
            edge = np.minimum(np.minimum(s, 1 - s), np.minimum(t, 1 - t))
            return 0.25 + 0.03 * noise[i, j] - 0.2 * np.exp(-edge / 0.03)

        mb.heightfield(at(-w / 2, -d / 2, 0.0), r @ [w, 0, 0], r @ [0, d * 0.85, 0],
                       [0, 0, 1], blanket, 40, 60)  # fmt: skip
        for sx in (-0.25, 0.25) if w > 1.2 else (0.0,):
            mb.ellipsoid(at(sx * w, d / 2 - 0.25, 0.45), [0.28, 0.15, 0.08], _rotz(yaw))
        mb.end_object()
    elif kind == "sofa":
        mb.box(at(0, 0, 0.2), [w, d, 0.4], yaw)
        mb.box(at(0, d / 2 - 0.1, 0.6), [w, 0.2, 0.5], yaw)
        for sx in (-1, 1):
            mb.box(at(sx * (w / 2 - 0.1), 0, 0.5), [0.2, d, 0.3], yaw)
        nc = max(1, int((w - 0.4) / 0.6))
        for i in range(nc):
            lx = -w / 2 + 0.2 + (i + 0.5) * (w - 0.4) / nc
            mb.box(at(lx, -0.05, 0.45), [(w - 0.4) / nc - 0.02, d - 0.25, 0.12], yaw)
            if rng.random() < 0.5:
                mb.ellipsoid(at(lx, d / 2 - 0.3, 0.65), [0.2, 0.08, 0.18],
                             _rotz(yaw) @ axis_angle([1, 0, 0], 0.3))  # fmt: skip
        mb.end_object(absorb=0.3 if rng.random() < 0.3 else 0.0)
    elif kind == "bin":
        rad = min(w, d) / 2
        mb.cylinder(at(0, 0, h / 2), rad, h)
        mb.end_object(absorb=0.3 if rng.random() < 0.3 else 0.0)
    elif kind == "plant":
        rad = min(w, d) / 2
        ph = rng.uniform(0.2, 0.45)
        mb.cylinder(at(0, 0, ph / 2), rad * 0.6, ph)
        for _ in range(rng.integers(8, 25)):
            p = at(*rng.normal(0, rad * 0.6, size=2), ph + rng.uniform(0.05, h - ph))
            mb.ellipsoid(p, rng.uniform(0.04, 0.12, size=3), random_rotation(rng), res=4)
        mb.end_object()
    elif kind == "pillar":
        if rng.random() < 0.5:
            mb.cylinder(at(0, 0, height_room / 2), min(w, d) / 2, height_room)
        else:
            mb.box(at(0, 0, height_room / 2), [w, d, height_room], yaw)
        mb.end_object()
    elif kind == "boxes":  # stacked cardboard boxes
        z = 0.0
        for _ in range(rng.integers(1, 4)):
            s = np.array([w, d, rng.uniform(0.2, 0.5)]) * rng.uniform(0.7, 1.0, size=3)
            mb.box(at(*rng.uniform(-0.05, 0.05, size=2), z + s[2] / 2), s, yaw + rng.uniform(-0.2, 0.2))
            z += s[2]
        mb.end_object()
    elif kind == "chair":
        _chair(mb, rng, at(0, 0, 0), yaw)


def _chair(mb: MeshBuilder, rng, p, yaw) -> None:
    r = _rotz(yaw)

    def at(lx, ly, z):
        return p + r @ np.array([lx, ly, z])

    s, sh = rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.5)
    if rng.random() < 0.5:  # four legs
        mb.box(at(0, 0, sh), [s, s, 0.04], yaw)
        for sx in (-1, 1):
            for sy in (-1, 1):
                mb.box(at(sx * (s / 2 - 0.03), sy * (s / 2 - 0.03), sh / 2), [0.03, 0.03, sh], yaw)
    else:  # office chair
        mb.box(at(0, 0, sh), [s, s, 0.08], yaw)
        mb.cylinder(at(0, 0, sh / 2), 0.025, sh, res=8)
        for k in range(5):
            a = yaw + k * 2 * np.pi / 5
            mb.box(p + [0.15 * np.cos(a), 0.15 * np.sin(a), 0.05], [0.3, 0.04, 0.04], a)
    bh = rng.uniform(0.35, 0.55)
    mb.box(at(0, s / 2 - 0.02, sh + bh / 2), [s, 0.04, bh], rot=r @ axis_angle([1, 0, 0], -0.1))
    mb.end_object(absorb=0.3 if rng.random() < 0.2 else 0.0)


_FURNITURE = {
    # kind: (w range, d range, h range, along wall probability)
    "table": ((0.8, 2.0), (0.6, 1.0), (0.7, 0.78), 0.3),
    "desk": ((1.0, 1.8), (0.6, 0.8), (0.72, 0.76), 0.9),
    "shelf": ((0.6, 1.6), (0.25, 0.4), (0.8, 2.2), 1.0),
    "cabinet": ((0.4, 2.4), (0.4, 0.65), (0.5, 2.0), 1.0),
    "bed": ((0.9, 1.8), (1.9, 2.1), (0.5, 0.6), 1.0),
    "sofa": ((1.4, 2.4), (0.8, 1.0), (0.8, 0.9), 0.7),
    "bin": ((0.25, 0.45), (0.25, 0.45), (0.3, 0.7), 0.7),
    "plant": ((0.3, 0.6), (0.3, 0.6), (0.6, 1.6), 0.6),
    "pillar": ((0.3, 0.6), (0.3, 0.6), (2.0, 2.0), 0.1),
    "boxes": ((0.3, 0.7), (0.3, 0.6), (0.3, 1.0), 0.6),
    "chair": ((0.5, 0.5), (0.5, 0.5), (0.9, 0.9), 0.2),
}
_FURN_P = {
    "table": 2, "desk": 2, "shelf": 2.5, "cabinet": 2.5, "bed": 0.6, "sofa": 1,
    "bin": 1, "plant": 1, "pillar": 0.3, "boxes": 1.2, "chair": 1.5,
}  # fmt: skip


def _wall_items(mb: MeshBuilder, rng, occ: _Occupancy, w, d, h) -> None:
    """Doors, windows, radiators, pictures, skirting boards, ceiling lights."""
    walls = [  # (start, direction, inward normal, length)
        (np.array([0.0, 0.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), w),
        (np.array([w, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), d),
        (np.array([w, d]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), w),
        (np.array([0.0, d]), np.array([0.0, -1.0]), np.array([1.0, 0.0]), d),
    ]
    for st, dr, nr, ln in walls:
        yaw = np.arctan2(dr[1], dr[0])
        if rng.random() < 0.6:  # skirting board
            c = st + dr * ln / 2 + nr * 0.01
            mb.box([*c, 0.05], [ln, 0.02, 0.1], yaw)
        for _ in range(rng.poisson(2.5)):
            s = rng.uniform(0.3, ln - 0.3) if ln > 0.8 else ln / 2
            k = rng.integers(4)
            c = st + dr * s
            if k == 0:  # picture / whiteboard / screen
                a, b = rng.uniform(0.3, 1.5), rng.uniform(0.3, 1.0)
                z = rng.uniform(1.2, min(h - 0.3, 2.0))
                mb.box([*(c + nr * 0.015), z], [a, 0.03, b], yaw)
                mb.end_object(absorb=0.6 if rng.random() < 0.3 else 0.0)
            elif k == 1:  # window: frame with glass (sensor sees through / misses)
                a, b = rng.uniform(0.8, 1.8), rng.uniform(1.0, 1.5)
                z = rng.uniform(0.8, 1.0) + b / 2
                z = min(z, h - b / 2 - 0.1)
                mb.box([*(c + nr * 0.005), z], [a, 0.01, b], yaw)
                mb.end_object(absorb=0.95)
                for dz in (-b / 2, b / 2):
                    mb.box([*(c + nr * 0.04), z + dz], [a + 0.1, 0.08, 0.06], yaw)
                for ds in (-a / 2, 0.0, a / 2):
                    mb.box([*(c + dr * ds + nr * 0.04), z], [0.06, 0.08, b], yaw)
                mb.box([*(c + nr * 0.1), z - b / 2 - 0.03], [a + 0.2, 0.2, 0.03], yaw)  # sill
                mb.end_object()
                if rng.random() < 0.5:  # radiator under the window
                    nf = int(a / 0.06)
                    for i in range(nf):
                        mb.box([*(c + dr * (-a / 2 + (i + 0.5) * a / nf) + nr * 0.08), 0.45],
                               [0.025, 0.08, 0.6], yaw)  # fmt: skip
                    mb.end_object()
            elif k == 2:  # door with frame
                a = rng.uniform(0.8, 1.0)
                mb.box([*(c + nr * 0.02), 1.02], [a, 0.04, 2.04], yaw)
                mb.box([*(c + dr * a * 0.4 + nr * 0.07), 1.0], [0.12, 0.05, 0.03], yaw)
                for ds in (-a / 2 - 0.04, a / 2 + 0.04):
                    mb.box([*(c + dr * ds + nr * 0.02), 1.05], [0.08, 0.04, 2.1], yaw)
                mb.box([*(c + nr * 0.02), 2.1], [a + 0.16, 0.04, 0.08], yaw)
                mb.end_object()
                occ.mark(*(c + nr * 0.5), a, 1.0, yaw)  # keep the door free
            else:  # wall shelf with clutter
                a = rng.uniform(0.6, 1.2)
                z = rng.uniform(1.0, 1.8)
                cc = c + nr * 0.12
                mb.box([*cc, z], [a, 0.24, 0.03], yaw)
                mb.end_object()
                _clutter_on(mb, rng, *cc, z + 0.015, a, 0.24, yaw, rng.integers(1, 5))
                mb.end_object()
        mb.end_object()
    for _ in range(rng.poisson(2)):  # ceiling lights
        p = rng.uniform([0.5, 0.5], [w - 0.5, d - 0.5])
        if rng.random() < 0.5:
            mb.box([*p, h - 0.04], [rng.uniform(0.3, 1.2), rng.uniform(0.2, 0.6), 0.08], 0.0)
        else:
            mb.cylinder([*p, h - 0.1], rng.uniform(0.1, 0.3), 0.2)
        mb.end_object(absorb=0.5)


def make_scene(rng: np.random.Generator, clutter: float = 1.0) -> Scene:
    """A random room: shell (maybe L-shaped / partitioned), wall items, furniture, clutter."""
    w, d = rng.uniform(3.0, 8.0), rng.uniform(3.0, 8.0)
    h = rng.uniform(2.4, 3.0)
    mb = MeshBuilder()
    occ = _Occupancy(w, d)
    t = 0.2
    mb.box([w / 2, d / 2, -t / 2], [w + 2 * t, d + 2 * t, t])  # floor
    mb.end_object()
    mb.box([w / 2, d / 2, h + t / 2], [w + 2 * t, d + 2 * t, t])  # ceiling
    mb.end_object()
    for c, s in (
        ([-t / 2, d / 2], [t, d + 2 * t]),
        ([w + t / 2, d / 2], [t, d + 2 * t]),
        ([w / 2, -t / 2], [w + 2 * t, t]),
        ([w / 2, d + t / 2], [w + 2 * t, t]),
    ):
        mb.box([*c, h / 2], [*s, h])
        mb.end_object()
    if rng.random() < 0.3:  # L-shape: a solid block in one corner
        bw, bd = w * rng.uniform(0.25, 0.5), d * rng.uniform(0.25, 0.5)
        bx = rng.choice([bw / 2, w - bw / 2])
        by = rng.choice([bd / 2, d - bd / 2])
        mb.box([bx, by, h / 2], [bw, bd, h])
        mb.end_object()
        occ.mark(bx, by, bw, bd, 0.0)
    if rng.random() < 0.25 and max(w, d) > 4.5:  # partition wall with an opening
        if w > d:
            x = rng.uniform(0.35, 0.65) * w
            ln = d * rng.uniform(0.4, 0.7)
            y = ln / 2 if rng.random() < 0.5 else d - ln / 2
            mb.box([x, y, h / 2], [0.1, ln, h])
            occ.mark(x, y, 0.1, ln, 0.0)
        else:
            y = rng.uniform(0.35, 0.65) * d
            ln = w * rng.uniform(0.4, 0.7)
            x = ln / 2 if rng.random() < 0.5 else w - ln / 2
            mb.box([x, y, h / 2], [ln, 0.1, h])
            occ.mark(x, y, ln, 0.1, 0.0)
        mb.end_object()
    if rng.random() < 0.3:  # rug: a slightly bumpy low heightfield
        rw, rd = rng.uniform(1.0, 2.5), rng.uniform(1.0, 2.0)
        p0 = rng.uniform([0.3, 0.3], [max(0.31, w - rw - 0.3), max(0.31, d - rd - 0.3)])
        nz = smooth_noise(rng, (30, 30), 2)
        mb.heightfield([*p0, 0.0], [rw, 0, 0], [0, rd, 0], [0, 0, 1],
                       lambda s, t_: 0.012 + 0.004 * nz[(s * 29).astype(int), (t_ * 29).astype(int)],
                       30, 30)  # fmt: skip
        mb.end_object()
    if rng.random() < 0.4:  # curtain: folds hanging along a wall
        cw = rng.uniform(1.0, 2.5)
        x0 = rng.uniform(0.2, max(0.21, w - cw - 0.2))
        per, amp = rng.uniform(0.08, 0.2), rng.uniform(0.03, 0.06)
        ph = rng.uniform(0, 6.3)
        mb.heightfield([x0, d - 0.12, 0.1], [cw, 0, 0], [0, 0, h - 0.25], [0, -1, 0],
                       lambda s, t_: amp * np.sin(2 * np.pi * s * cw / per + ph + 0.5 * t_),
                       int(cw / 0.02), 12)  # fmt: skip
        mb.end_object()
    _wall_items(mb, rng, occ, w, d, h)

    kinds = list(_FURN_P)
    prob = np.array([_FURN_P[k] for k in kinds])
    prob = prob / prob.sum()
    anchors: list[list[float]] = []
    n_furn = int(clutter * rng.uniform(0.8, 1.4) * w * d / 1.5) + 3
    for _ in range(n_furn):
        kind = kinds[rng.choice(len(kinds), p=prob)]
        wr, dr, hr, pw = _FURNITURE[kind]
        fw, fd = rng.uniform(*wr), rng.uniform(*dr)
        fh = rng.uniform(*hr)
        for _try in range(20):
            if rng.random() < pw:  # against a wall, front facing into the room
                side = rng.integers(4)
                along = rng.uniform(fw / 2, (w if side % 2 == 0 else d) - fw / 2)
                off = fd / 2 + 0.02
                cx, cy = [(along, d - off), (off, along), (w - along, off), (w - off, d - along)][side]
                # local +y is the back of the item: point it at the wall
                yaw = [0.0, np.pi / 2, np.pi, -np.pi / 2][side]
            else:
                cx, cy = rng.uniform(0.3, w - 0.3), rng.uniform(0.3, d - 0.3)
                yaw = rng.uniform(-np.pi, np.pi)
            pad = 0.45 if kind in ("table", "desk") else 0.05
            if occ.fits(cx, cy, fw, fd, yaw, pad=pad):
                _furniture(mb, rng, kind, cx, cy, fw, fd, fh, yaw, h)
                anchors.append([cx, cy, min(fh, 1.2) * 0.6])
                mb.end_object()
                grow = 0.8 if kind in ("table", "desk") else 0.0
                occ.mark(cx, cy, fw + grow, fd + grow, yaw)
                break
    # floor clutter
    for _ in range(int(clutter * rng.poisson(w * d / 2))):
        cx, cy = rng.uniform(0.2, w - 0.2), rng.uniform(0.2, d - 0.2)
        s = rng.uniform(0.1, 0.4)
        if occ.fits(cx, cy, s, s, 0.0, pad=0.0):
            _clutter_on(mb, rng, cx, cy, 0.0, s * 2, s * 2, rng.uniform(-3, 3), 1)
            anchors.append([cx, cy, 0.1])
            mb.end_object(absorb=0.3 if rng.random() < 0.2 else 0.0)
            occ.mark(cx, cy, s, s, 0.0)
    # camera free space: away from obstacles and walls
    dist = ndimage.distance_transform_edt(~occ.grid) * occ.cell
    xs = (np.arange(occ.nx) + 0.5) * occ.cell
    ys = (np.arange(occ.ny) + 0.5) * occ.cell
    wall = np.minimum.outer(np.minimum(xs, w - xs), np.ones(occ.ny))
    wall = np.minimum(wall, np.minimum(ys, d - ys)[None, :])
    free = (dist > 0.4) & (wall > 0.5)
    if not free.any():
        free = wall > 0.5
    anc = np.array(anchors) if anchors else None
    return Scene(mb.objects, (w, d, h), free, occ.cell, anc)


# ----------------------------------------------------------------------------- trajectory


def _look_at(pos: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """Camera-to-world rotation, OpenCV camera axes (x right, y down, z forward), z up world."""
    f = target - pos
    f = f / np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    if np.linalg.norm(r) < 1e-6:
        r = np.array([1.0, 0.0, 0.0])
    r = r / np.linalg.norm(r)
    dn = np.cross(f, r)
    rot = np.stack([r, dn, f], axis=1)
    return rot @ axis_angle([0, 0, 1], roll)


def _sample_free(scene: Scene, rng, n: int) -> np.ndarray:
    ij = np.argwhere(scene.free)
    k = ij[rng.integers(len(ij), size=n)]
    return (k + rng.uniform(0, 1, size=k.shape)) * scene.cell


def _smooth_jitter(rng, n: int, amp: float, period: float) -> np.ndarray:
    """A sum of random sinusoids, [n] samples, std about amp."""
    t = np.arange(n)
    out = np.zeros(n)
    for _ in range(4):
        p = period * rng.uniform(0.5, 2.0)
        out += np.sin(2 * np.pi * t / p + rng.uniform(0, 6.3))
    return out * amp / np.sqrt(2.0)


def make_trajectory(
    scene: Scene,
    rng: np.random.Generator,
    n_frames: int,
    speed: tuple[float, float] = (0.006, 0.02),
    look_at_objects: float = 0.7,
) -> np.ndarray:
    """Hand-held-like camera-to-world poses [n_frames,4,4] at 30 Hz in the scene's free space.

    A smooth spline through random free floor positions (1.2-1.8 m high) looking at smoothly
    moving targets in the room, plus hand shake (position, pitch, roll jitter).
    """
    w, d, h = scene.size
    v = rng.uniform(*speed)  # metres per frame
    # control points roughly 0.6-1.5 m apart
    pts = [_sample_free(scene, rng, 1)[0]]
    while len(pts) < 2 + int(n_frames * v / 0.6) + 2:
        for _ in range(30):
            c = _sample_free(scene, rng, 1)[0]
            if 0.4 < np.linalg.norm(c - pts[-1]) < 1.8:
                break
        pts.append(c)
    pts = np.array(pts)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    u = np.concatenate([[0], np.cumsum(seg)])
    z = rng.uniform(1.2, 1.8, size=len(pts))
    pos_s = CubicSpline(u, np.column_stack([pts, z]), bc_type="natural")
    # targets: points in the room, a bit away from the camera
    tg = []
    anc = scene.anchors
    for p in pts:
        q = None
        if anc is not None and rng.random() < look_at_objects:
            dist = np.linalg.norm(anc[:, :2] - p, axis=1)
            ok = np.flatnonzero((dist > 0.8) & (dist < 3.0))
            if len(ok):
                q = anc[ok[rng.integers(len(ok))]] + rng.normal(0, [0.2, 0.2, 0.1])
        if q is None:
            for _ in range(30):
                q2 = np.array([rng.uniform(0, w), rng.uniform(0, d)])
                if np.linalg.norm(q2 - p) > 1.5:
                    break
            q = np.array([*q2, rng.uniform(0.2, 1.4)])
        tg.append(q)
    tg = np.array(tg)
    dxy = tg[:, :2] - pts
    yaw = np.unwrap(np.arctan2(dxy[:, 1], dxy[:, 0]))
    pitch = np.arctan2(tg[:, 2] - z, np.linalg.norm(dxy, axis=1))
    ang_s = CubicSpline(u, np.column_stack([yaw, pitch]), bc_type="natural")
    s = np.arange(n_frames) * v + rng.uniform(0, 0.2)
    s = np.minimum(s, u[-1])
    pos = pos_s(s)
    ang = ang_s(s)
    for j in range(3):
        pos[:, j] += _smooth_jitter(rng, n_frames, 0.005, 25)
    pos[:, 0] = np.clip(pos[:, 0], 0.3, w - 0.3)
    pos[:, 1] = np.clip(pos[:, 1], 0.3, d - 0.3)
    pos[:, 2] = np.clip(pos[:, 2], 0.5, h - 0.3)
    ang[:, 0] += _smooth_jitter(rng, n_frames, np.deg2rad(1.5), 40)
    ang[:, 1] = np.clip(ang[:, 1] + _smooth_jitter(rng, n_frames, np.deg2rad(2), 60), -1.0, 0.5)
    fwd = np.column_stack(
        [np.cos(ang[:, 0]) * np.cos(ang[:, 1]), np.sin(ang[:, 0]) * np.cos(ang[:, 1]),
         np.sin(ang[:, 1])]
    )  # fmt: skip
    tgt = pos + fwd
    roll = _smooth_jitter(rng, n_frames, np.deg2rad(3), 80) + rng.normal(0, np.deg2rad(2))
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    for i in range(n_frames):
        poses[i, :3, :3] = _look_at(pos[i], tgt[i], roll[i])
        poses[i, :3, 3] = pos[i]
    return poses

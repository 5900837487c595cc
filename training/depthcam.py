"""A simulated Kinect-class depth camera: how it sees a scene and how its frames fuse.

Camera holds the pinhole intrinsics and the noise model's knobs; Sensor renders a scene
(synth.Scene) with Open3D's Embree ray caster and applies a Kinect v1 noise model (disparity
noise and 1/8 px quantisation, so depth error grows with z^2; holes at depth edges, projector
shadows, grazing angles and dark/shiny surfaces); voxel_average and fuse merge frames into
3DMatch-style fragments. See DATA.md for the knobs and the measured statistics.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import open3d as o3d
from scipy import ndimage

from .meshes import smooth_noise

if TYPE_CHECKING:
    from .synth import Scene

# ----------------------------------------------------------------------------- camera


@dataclass
class Camera:
    """Pinhole depth camera (Kinect v1 defaults) and its noise model."""

    width: int = 640
    height: int = 480
    fx: float = 585.0
    fy: float = 585.0
    cx: float = 320.0
    cy: float = 240.0
    z_min: float = 0.4
    z_max: float = 4.0
    baseline: float = 0.075  # IR projector to IR camera, metres (projector shadows, disparity)
    # disparity noise (px); with the 1/8 px quantisation the total is sigma_z ~ 1.5e-3 z^2 m
    disp_sigma: float = 0.055
    disp_quant: float = 1.0 / 8.0  # Kinect v1 sub-pixel disparity step
    lateral_sigma: float = 0.5  # pixel jitter of the depth sample (px)
    correlated: float = 0.7  # share of disparity noise variance that is spatially correlated
    corr_px: int = 8  # correlation length of that share (block matching window), pixels
    grazing_deg: tuple[float, float] = (70.0, 84.0)  # dropout ramps between these angles
    edge_jump: float = 0.05  # depth discontinuity threshold (m, plus 3% of z)
    edge_dilate: int = 2  # max pixels dropped on each side of a discontinuity
    blob_fraction: tuple[float, float] = (0.0, 0.08)  # random missing regions per frame
    speckle: float = 0.01  # isolated missing pixels

    def rays_cam(self) -> np.ndarray:
        """Per-pixel ray directions in the camera frame with z = 1 (so t_hit is depth)."""
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones(u.shape)], axis=-1)
        return d.astype(np.float32)

    def backproject(self, depth: np.ndarray) -> np.ndarray:
        """Depth image (0 = missing) to camera-frame points [N,3]."""
        v, u = np.nonzero(depth > 0)
        z = depth[v, u]
        x = (u - self.cx) / self.fx * z
        y = (v - self.cy) / self.fy * z
        return np.stack([x, y, z], axis=1).astype(np.float32)


# ----------------------------------------------------------------------------- rendering


def _upsample(a: np.ndarray, shape: tuple[int, int], order: int = 1) -> np.ndarray:
    """Interpolate a coarse random field to an image shape (exactly that shape)."""
    out = ndimage.zoom(a, (shape[0] / a.shape[0], shape[1] / a.shape[1]), order=order)
    out = out[: shape[0], : shape[1]]
    if out.shape != tuple(shape):
        out = np.pad(out, [(0, shape[0] - out.shape[0]), (0, shape[1] - out.shape[1])], "edge")
    return out


@dataclass
class Sensor:
    """Per-sequence sensor state: intrinsics, noise model, fixed depth distortion."""

    cam: Camera
    rng: np.random.Generator
    noise: float = 1.0  # scales every noise / dropout knob
    _rays: np.ndarray = field(init=False, repr=False)
    _distort: np.ndarray = field(init=False, repr=False)
    _jitter: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._rays = self.cam.rays_cam().reshape(-1, 3)
        # a smooth fixed-pattern depth distortion (Kinect v1 has a few mm to ~1 cm at 3 m)
        c = self.cam
        u, v = np.meshgrid((np.arange(c.width) - c.cx) / c.fx, (np.arange(c.height) - c.cy) / c.fy)
        a = self.rng.normal(0, 0.004) * self.noise
        field_ = _upsample(smooth_noise(self.rng, (6, 8), 1.0), (c.height, c.width), 3)
        self._jitter = np.rint(
            self.rng.normal(0, c.lateral_sigma * self.noise, (4, 2, c.height, c.width))
        ).astype(np.int16)
        self._distort = (1 + a * (u**2 + v**2) + 0.002 * self.noise * field_).astype(np.float32)

    def render(self, scene: Scene, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Noisy depth (0 = missing) and clean depth, both [H,W] float32, for a camera pose."""
        c, rng, k = self.cam, self.rng, self.noise
        rot, tr = pose[:3, :3].astype(np.float32), pose[:3, 3].astype(np.float32)
        dirs = self._rays @ rot.T
        rays = np.concatenate([np.broadcast_to(tr, dirs.shape), dirs], axis=1)
        ans = scene.raycaster.cast_rays(o3d.core.Tensor(rays), nthreads=1)
        z = ans["t_hit"].numpy().reshape(c.height, c.width)
        gid = ans["geometry_ids"].numpy().reshape(c.height, c.width).astype(np.int64)
        nrm = ans["primitive_normals"].numpy().reshape(c.height, c.width, 3)
        hit = np.isfinite(z)
        z = np.where(hit, z, 0.0).astype(np.float32)
        clean = z.copy()
        gid = np.where(hit, gid, len(scene.absorb) - 1)
        keep = hit.copy()
        # grazing incidence
        dn = dirs.reshape(c.height, c.width, 3)
        cosang = np.abs((nrm * dn).sum(-1)) / np.linalg.norm(dn, axis=-1)
        lo, hi = np.cos(np.deg2rad(c.grazing_deg[0])), np.cos(np.deg2rad(c.grazing_deg[1]))
        p_graz = np.clip((lo - cosang) / (lo - hi), 0, 1)
        u01 = rng.random(z.shape, dtype=np.float32)
        keep &= u01 >= p_graz * min(1.0, k)
        # projector shadow: the projector (baseline along camera x) must see the point too
        if c.baseline > 0:
            proj = tr + rot[:, 0] * c.baseline
            pts = tr + dn * z[..., None]
            sh_dirs = (pts - proj).reshape(-1, 3)
            sh = np.concatenate([np.broadcast_to(proj, sh_dirs.shape), sh_dirs], axis=1)
            occl = scene.raycaster.test_occlusions(
                o3d.core.Tensor(sh[hit.ravel()].astype(np.float32)), tnear=0.0, tfar=0.98,
                nthreads=1,
            ).numpy()  # fmt: skip
            shadow = np.zeros(z.size, dtype=bool)
            shadow[np.flatnonzero(hit.ravel())[occl]] = True
            keep &= ~shadow.reshape(z.shape)
        # dark / shiny objects: blobs of missing depth on them
        ab = scene.absorb[gid] * min(1.0, k)
        blob = _upsample(smooth_noise(rng, (24, 32), 1.0), z.shape)
        pblob = 0.5 + 0.5 * np.tanh(blob)  # in (0,1), spatially smooth
        keep &= pblob >= ab
        # random missing regions
        frac = rng.uniform(*c.blob_fraction) * k
        if frac > 0:
            b2 = _upsample(smooth_noise(rng, (12, 16), 1.0), z.shape)
            keep &= b2 < np.quantile(b2, 1 - frac)
        keep &= np.roll(u01, int(rng.integers(1, z.size)), axis=None) >= c.speckle * k
        # lateral jitter of where depth is sampled
        if c.lateral_sigma > 0:
            vv, uu = np.indices(z.shape)
            jit = self._jitter[int(rng.integers(len(self._jitter)))]
            sh_ = int(rng.integers(0, z.size))
            du = np.roll(jit[0], sh_, axis=None)
            dv = np.roll(jit[1], sh_ // 7, axis=None)
            ui = np.clip(uu + du, 0, c.width - 1)
            vi = np.clip(vv + dv, 0, c.height - 1)
            z = z[vi, ui]
            keep = keep[vi, ui]
        # depth discontinuities: drop a band of pixels around them
        zz = np.where(keep, z, 0.0)
        jump = np.zeros(z.shape, dtype=bool)
        thr = c.edge_jump + 0.03 * z
        dx = np.abs(np.diff(z, axis=1)) > thr[:, 1:]
        dy = np.abs(np.diff(z, axis=0)) > thr[1:, :]
        jump[:, 1:] |= dx
        jump[:, :-1] |= dx
        jump[1:, :] |= dy
        jump[:-1, :] |= dy
        if c.edge_dilate > 0 and k > 0:
            it = int(rng.integers(1, c.edge_dilate + 1))
            jump = ndimage.binary_dilation(jump, iterations=it)
        keep &= ~jump
        # disparity noise (white + spatially correlated) and quantisation
        fb = c.fx * c.baseline
        disp = fb / np.maximum(zz * self._distort, 1e-3)
        sig = c.disp_sigma * k
        white = rng.standard_normal(z.shape, dtype=np.float32) * (sig * np.sqrt(1 - c.correlated))
        g = c.corr_px
        corr = _upsample(rng.standard_normal((-(-c.height // g), -(-c.width // g))), z.shape)
        disp = disp + white + corr * sig * np.sqrt(c.correlated) / max(corr.std(), 1e-6)
        if c.disp_quant > 0 and k > 0:
            disp = np.rint(disp / c.disp_quant) * c.disp_quant
        zn = fb / np.maximum(disp, 1e-3)
        keep &= (zn >= c.z_min) & (zn <= c.z_max) & (zz > 0)
        return np.where(keep, zn, 0.0).astype(np.float32), clean


# ----------------------------------------------------------------------------- fusion


def voxel_average(points: np.ndarray, voxel: float, min_count: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Mean point per voxel and the number of points that fell in it."""
    if len(points) == 0:
        return points.reshape(0, 3).astype(np.float32), np.zeros(0, dtype=np.int64)
    q = np.floor(points / voxel).astype(np.int64)
    q -= q.min(axis=0)
    m = q.max(axis=0) + 1
    key = (q[:, 0] * m[1] + q[:, 1]) * m[2] + q[:, 2]
    _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    sums = np.zeros((len(cnt), 3))
    for k in range(3):
        sums[:, k] = np.bincount(inv, weights=points[:, k], minlength=len(cnt))
    mean = sums / cnt[:, None]
    ok = cnt >= min_count
    return mean[ok].astype(np.float32), cnt[ok]


def fuse(
    clouds: list[np.ndarray], poses: list[np.ndarray], voxel: float = 0.02, min_count: int = 2
) -> np.ndarray:
    """Fuse camera-frame clouds into the first frame's coordinates (3DMatch-style fragment).

    A voxel-averaged union; voxels seen by fewer than `min_count` points are dropped (like a
    TSDF's weight threshold, this removes isolated flying points)."""
    inv0 = np.linalg.inv(poses[0])
    parts = []
    for p, t in zip(clouds, poses, strict=True):
        rel = inv0 @ t
        parts.append(p @ rel[:3, :3].T.astype(np.float32) + rel[:3, 3].astype(np.float32))
    pts, _ = voxel_average(np.concatenate(parts), voxel, min_count)
    return pts

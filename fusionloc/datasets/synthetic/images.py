"""Photo-like images of the true world, and their Cityscapes-palette masks.

Per pixel: the true world is ray cast (VirtualCamera), the hit's material gives a procedural albedo (plaster
and brick with colour variation and noise, darker glass reflecting the sky, roof tiles, asphalt, paving,
foliage), lit by a sun (normal . sun, with cast shadows from occlusion rays towards the sun) and the sky
(ambient); the sky is a gradient with faint clouds.  Then a camera: auto exposure with jitter, vignetting,
slight blur, sensor noise.  Lens distortion comes from the CameraModel (the ray caster applies it).
"""

from __future__ import annotations

import numpy as np

from fusionloc.datasets.synthetic import materials as M
from fusionloc.render import VirtualCamera
from fusionloc.types import NO_HIT_CLASS, CameraModel
from fusionloc.types import SurfaceClass as SC

#: Cityscapes colours (RGB) by label name
CITYSCAPES = {
    "road": (128, 64, 128), "sidewalk": (244, 35, 232), "building": (70, 70, 70), "wall": (102, 102, 156),
    "fence": (190, 153, 153), "pole": (153, 153, 153), "traffic sign": (220, 220, 0),
    "vegetation": (107, 142, 35), "terrain": (152, 251, 152), "sky": (70, 130, 180), "car": (0, 0, 142),
    "unlabeled": (0, 0, 0),
}
CLASS_LABEL = {
    SC.OTHER: "unlabeled", SC.WALL: "building", SC.ROOF: "building", SC.GROUND: "building",
    SC.CLOSURE: "building", SC.OUTER_CEILING: "building", SC.OUTER_FLOOR: "building", SC.WINDOW: "building",
    SC.DOOR: "building", SC.INSTALLATION: "building", SC.WINDOW_FRAME: "building", SC.ROAD: "road",
    SC.SIDEWALK: "sidewalk", SC.VEHICLE: "car", SC.VEGETATION: "vegetation", SC.POLE: "pole",
    SC.FURNITURE: "fence", SC.TERRAIN: "terrain",
}
MASK_LUT = np.zeros((256, 3), np.uint8)
for _c, _name in CLASS_LABEL.items():
    MASK_LUT[int(_c)] = CITYSCAPES[_name]
MASK_LUT[NO_HIT_CLASS] = CITYSCAPES["sky"]

_SKY_ZENITH = np.array([0.30, 0.50, 0.85], np.float32)
_SKY_HORIZON = np.array([0.78, 0.84, 0.92], np.float32)


def _value_noise(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Tileable fractal noise, zero mean, unit std (float32, size x size)."""
    out = np.zeros((size, size), np.float32)
    amp = 1.0
    for cells in (4, 8, 16, 32, 64, 128, 256):
        g = rng.standard_normal((cells, cells)).astype(np.float32)
        rep = size // cells
        up = np.kron(g, np.ones((rep, rep), np.float32))
        # smooth the blocks (periodic box blur) for value-noise look
        if rep > 1:
            k = rep
            up = (np.roll(up, k // 2, 0) + up) * 0.5
            up = (np.roll(up, k // 2, 1) + up) * 0.5
        out += amp * up
        amp *= 0.7
    out -= out.mean()
    out /= out.std() + 1e-6
    return out


def sky_colour(d: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
    """(N,3) sky radiance for unit directions (N,3) (world, z up)."""
    el = np.clip(d[:, 2], -0.2, 1.0)
    w = np.sqrt(np.clip(el, 0, 1))[:, None]
    c = _SKY_HORIZON * (1 - w) + _SKY_ZENITH * w
    if noise is not None:
        az = np.arctan2(d[:, 1], d[:, 0])
        n = noise.shape[0]
        iu = ((az / (2 * np.pi) + 0.5) * n * 2).astype(np.int64) % n
        iv = (np.clip(el, 0, 1) * n * 0.7).astype(np.int64) % n
        cloud = np.clip(noise[iv, iu] * 0.5 - 0.2, 0, 1)[:, None] * (el[:, None] > 0.02)
        c = c * (1 - cloud) + np.array([0.92, 0.93, 0.95], np.float32) * cloud
    return c.astype(np.float32)


def _hash01(*ints) -> np.ndarray:
    h = np.zeros_like(np.asarray(ints[0]), dtype=np.uint64)
    for k, v in enumerate(ints):
        h ^= (np.asarray(v).astype(np.int64).astype(np.uint64) + np.uint64(0x9E3779B9 + k)) * np.uint64(0x85EBCA6B)
        h ^= h >> np.uint64(13)
        h *= np.uint64(0xC2B2AE35)
        h ^= h >> np.uint64(16)
    return (h % np.uint64(10007)).astype(np.float32) / 10007.0


class PhotoRenderer:
    """Renders photo-like images of a true world (mesh + per-triangle material codes)."""

    def __init__(self, mesh, material: np.ndarray, *, seed: int = 0, sun_azimuth_deg: float = 140.0,
                 sun_elevation_deg: float = 40.0, shadows: bool = True):
        self.vc = VirtualCamera(mesh)
        self.material = np.asarray(material, np.int32)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 99]))
        self.noise = _value_noise(rng, 256)
        self.noise_fine = rng.standard_normal((256, 256)).astype(np.float32)
        az, el = np.deg2rad(sun_azimuth_deg), np.deg2rad(sun_elevation_deg)
        self.sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], np.float32)
        self.shadows = shadows
        self.seed = seed
        self._prep: dict = {}
        codes = np.arange(20 * 100)
        self.lut = M.base_colour(codes).astype(np.float32)

    # ---------------------------------------------------------------------------------------- textures
    def _tex(self, a: np.ndarray, b: np.ndarray, scale: float, fine: bool = False) -> np.ndarray:
        n = self.noise_fine if fine else self.noise
        size = n.shape[0]
        return n[(b * scale).astype(np.int64) % size, (a * scale).astype(np.int64) % size]

    def albedo(self, mat: np.ndarray, xyz: np.ndarray, nrm: np.ndarray, view: np.ndarray, tri: np.ndarray
               ) -> np.ndarray:
        pat = mat // 100
        col = self.lut[mat].copy()
        vertical = np.abs(nrm[:, 2]) < 0.7
        # facade coordinates (s along the wall, z up) or ground coordinates (x, y)
        hn = np.linalg.norm(nrm[:, :2], axis=1) + 1e-6
        s_w = (xyz[:, 0] * -nrm[:, 1] + xyz[:, 1] * nrm[:, 0]) / hn
        a = np.where(vertical, s_w, xyz[:, 0]).astype(np.float32)
        b = np.where(vertical, xyz[:, 2], xyz[:, 1]).astype(np.float32)
        coarse = self._tex(a, b, 1.5)
        fine = self._tex(a, b, 35.0, fine=True)
        k = np.full(len(mat), 0.05, np.float32)  # fine-noise strength per pattern
        kc = np.full(len(mat), 0.04, np.float32)

        sel = pat == M.PLASTER
        k[sel], kc[sel] = 0.05, 0.06
        sel = pat == M.BRICK
        if sel.any():
            row = np.floor(b[sel] / 0.075)
            sb = a[sel] + (row % 2) * 0.12
            col_i = np.floor(sb / 0.25)
            mortar = (b[sel] / 0.075 - row < 0.16) | (sb / 0.25 - col_i < 0.06)
            var = 0.82 + 0.36 * _hash01(row, col_i)
            c = col[sel] * var[:, None]
            c[mortar] = np.array([0.62, 0.60, 0.56], np.float32)
            col[sel] = c
            k[sel] = 0.06
        sel = np.isin(pat, [M.GLASS, M.CAR_GLASS])
        if sel.any():
            v = view[sel]
            n = nrm[sel]
            r = v - 2 * np.sum(v * n, axis=1, keepdims=True) * n
            refl = sky_colour(r)
            var = _hash01(tri[sel] // 2)[:, None]
            col[sel] = col[sel] * (0.7 + 0.6 * var) + 0.45 * refl * (0.5 + 0.5 * var)
            k[sel], kc[sel] = 0.02, 0.1
        sel = pat == M.ROOF_TILE
        if sel.any():
            zz = b[sel] / 0.16
            line = (zz - np.floor(zz)) < 0.2
            tile = _hash01(np.floor(zz), np.floor(a[sel] / 0.3))
            col[sel] = col[sel] * (0.85 + 0.3 * tile[:, None]) * np.where(line, 0.7, 1.0)[:, None]
        sel = pat == M.PAVING
        if sel.any():
            ga, gb = a[sel] / 0.3, b[sel] / 0.3
            joint = ((ga - np.floor(ga)) < 0.06) | ((gb - np.floor(gb)) < 0.06)
            tile = _hash01(np.floor(ga), np.floor(gb))
            col[sel] = col[sel] * (0.9 + 0.2 * tile[:, None]) * np.where(joint, 0.7, 1.0)[:, None]
        for p, kf, kk in ((M.ASPHALT, 0.18, 0.12), (M.FOLIAGE, 0.45, 0.25), (M.GRASS, 0.35, 0.2),
                          (M.ROOF_FLAT, 0.2, 0.1), (M.MARKING, 0.06, 0.1), (M.BARK, 0.3, 0.1)):
            sel = pat == p
            k[sel], kc[sel] = kf, kk
        col *= (1 + k * fine + kc * coarse)[:, None]
        # dirt towards the ground on facades
        low = vertical & (xyz[:, 2] < 1.0) & np.isin(pat, [M.PLASTER, M.BRICK])
        col[low] *= (0.85 + 0.15 * np.clip(xyz[low, 2], 0, 1))[:, None].astype(np.float32)
        return np.clip(col, 0, 1.5)

    # ------------------------------------------------------------------------------------------ render
    def _prepare(self, camera: CameraModel) -> dict:
        prep = self._prep.get(camera)
        if prep is None:
            from fusionloc.render.camera import pixel_rays_cam

            H, W = camera.height, camera.width
            yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
            rr = ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / (0.25 * (W * W + H * H))
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, W, H]))
            prep = {"rays": pixel_rays_cam(camera).reshape(-1, 3).astype(np.float32),
                    "vignette": np.repeat((1 - 0.25 * rr)[..., None], 3, axis=2),
                    "noise": rng.standard_normal((H + 32, W + 32, 3), dtype=np.float32)}
            self._prep = {camera: prep}
        return prep

    def exposure_for(self, mean_linear: float, jitter: float) -> float:
        """Auto exposure towards a mean of 0.42, with a per-frame jitter (log-normal factor)."""
        return 0.42 / max(mean_linear, 1e-3) ** 0.85 * float(np.exp(jitter))

    def render(self, camera: CameraModel, T_world_cam: np.ndarray, rng: np.random.Generator | None = None,
               exposure_jitter: float = 0.06) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(image (H,W,3) uint8 RGB, mask (H,W,3) uint8 Cityscapes RGB, surface class (H,W) uint8).

        ``rng`` draws this frame's exposure jitter and noise offset (seed it per frame for determinism)."""
        import cv2

        rng = rng or np.random.default_rng(0)
        prep = self._prepare(camera)
        H, W = camera.height, camera.width
        R = T_world_cam[:3, :3].astype(np.float32)
        d = cv2.transform(prep["rays"].reshape(-1, 1, 3), R).reshape(-1, 3)
        eye = T_world_cam[:3, 3]
        res = self.vc.cast(np.broadcast_to(eye.astype(np.float32), d.shape), d)
        tri_all = res["triangle_id"]
        idx = np.flatnonzero(tri_all >= 0)
        miss = np.flatnonzero(tri_all < 0)
        img = np.empty((H * W, 3), np.float32)
        img[miss] = sky_colour(d[miss], self.noise)
        cls = np.full(H * W, NO_HIT_CLASS, np.uint8)
        if len(idx):
            tri = tri_all[idx]
            cls[idx] = self.vc.mesh.tri_class[tri]
            v = d[idx]
            xyz = (eye.astype(np.float32) + res["t_hit"][idx, None] * v).astype(np.float32)
            nrm = res["normal"][idx].astype(np.float32)
            flip = np.einsum("ij,ij->i", nrm, v) > 0
            nrm[flip] *= -1
            alb = self.albedo(self.material[tri], xyz, nrm, v, tri)
            ndl = nrm @ self.sun
            lit = np.flatnonzero(ndl > 0.0)
            sun = np.zeros(len(tri), np.float32)
            if len(lit):
                if self.shadows:
                    o = xyz[lit] + nrm[lit] * 0.03
                    occ = self.vc.occluded(o, np.broadcast_to(self.sun, o.shape))
                    lit = lit[~occ]
                sun[lit] = ndl[lit]
            amb = 0.42 + 0.18 * nrm[:, 2]
            light = amb[:, None] * _AMBIENT + 1.1 * sun[:, None] * _SUN
            img[idx] = alb * light
        img = img.reshape(H, W, 3)
        mean = float(img[::8, ::8].mean())
        img *= prep["vignette"]
        img *= self.exposure_for(mean, rng.normal(0, exposure_jitter))
        np.clip(img, 0, 1, out=img)
        img = cv2.pow(img, 1 / 2.2)
        img = cv2.GaussianBlur(img, (0, 0), 0.6)
        dy, dx = rng.integers(0, 32, 2)
        noise = prep["noise"][dy:dy + H, dx:dx + W]
        out = cv2.convertScaleAbs(img * 255.0 + noise * (1.5 + 3.0 * img))
        cls = cls.reshape(H, W)
        return out, MASK_LUT[cls], cls


_AMBIENT = np.array([0.85, 0.9, 1.0], np.float32)
_SUN = np.array([1.0, 0.95, 0.85], np.float32)

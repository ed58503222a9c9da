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
    """Tileable fractal value noise (bilinear octaves), zero mean, unit std (float32, size x size)."""
    import cv2

    out = np.zeros((size, size), np.float32)
    amp = 1.0
    for cells in (4, 8, 16, 32, 64, 128, 256):
        g = rng.standard_normal((cells, cells)).astype(np.float32)
        rep = size // cells
        if rep > 1:
            gp = np.pad(g, 1, mode="wrap")  # periodic: the texture tiles without seams
            up = cv2.resize(gp, ((cells + 2) * rep, (cells + 2) * rep), interpolation=cv2.INTER_LINEAR)
            g = up[rep + rep // 2: rep + rep // 2 + size, rep + rep // 2: rep + rep // 2 + size]
        out += amp * g
        amp *= 0.65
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
        self.shadow_full_res_max_width = 800
        self._prep: dict = {}
        codes = np.arange(20 * 100)
        self.lut = M.base_colour(codes).astype(np.float32)

    # ---------------------------------------------------------------------------------------- textures
    def _tex(self, a: np.ndarray, b: np.ndarray, scale: float, fine: bool = False) -> np.ndarray:
        n = self.noise_fine if fine else self.noise  # 256 x 256, tiling
        return n[(b * scale).astype(np.int32) & 255, (a * scale).astype(np.int32) & 255]

    def albedo(self, mat: np.ndarray, xyz: np.ndarray, nrm: np.ndarray, view: np.ndarray, tri: np.ndarray,
               footprint: np.ndarray | None = None) -> np.ndarray:
        """(N,3) albedo of the hit points from their material code, position and normal.

        footprint: (N,) metres one pixel covers on the surface; fine patterns (mortar, joints) fade to their
        mean colour where they get thinner than a pixel, as a lens would blur them (no moire)."""
        if footprint is None:
            footprint = np.zeros(len(mat), np.float32)
        pat = mat // 100
        col = self.lut[mat]
        vertical = np.abs(nrm[:, 2]) < 0.7
        # texture coordinates: on facades (s along the wall, z up), elsewhere ground (x, y)
        hn = np.hypot(nrm[:, 0], nrm[:, 1]) + 1e-6
        a = np.where(vertical, (xyz[:, 1] * nrm[:, 0] - xyz[:, 0] * nrm[:, 1]) / hn, xyz[:, 0])
        b = np.where(vertical, xyz[:, 2], xyz[:, 1])
        shade = 1 + _K_FINE[pat] * self._tex(a, b, 35.0, fine=True) + _K_COARSE[pat] * self._tex(a, b, 1.5)

        sel = np.flatnonzero(pat == M.BRICK)
        if len(sel):
            bs, as_ = b[sel] / 0.075, a[sel]
            row = np.floor(bs)
            sb = (as_ + (row % 2) * 0.12) / 0.25
            col_i = np.floor(sb)
            mortar = (bs - row < 0.16) | (sb - col_i < 0.06)
            brick = col[sel] * (0.82 + 0.36 * _hash01(row, col_i))[:, None]
            c = brick.copy()
            c[mortar] = _MORTAR
            fade = np.clip((footprint[sel] - 0.008) / 0.04, 0, 1)[:, None]  # mortar 1.2 cm, courses 7.5 cm
            col[sel] = c * (1 - fade) + (0.8 * brick + 0.2 * _MORTAR) * fade
        sel = np.flatnonzero((pat == M.GLASS) | (pat == M.CAR_GLASS))
        if len(sel):
            v, n = view[sel], nrm[sel]
            r = v - 2 * np.einsum("ij,ij->i", v, n)[:, None] * n
            var = _hash01(tri[sel] // 2)[:, None]
            col[sel] = col[sel] * (0.7 + 0.6 * var) + 0.45 * sky_colour(r) * (0.5 + 0.5 * var)
        sel = np.flatnonzero(pat == M.ROOF_TILE)
        if len(sel):
            zz = b[sel] / 0.16
            line = (zz - np.floor(zz)) < 0.2
            tile = _hash01(np.floor(zz), np.floor(a[sel] / 0.3))
            fade = np.clip((footprint[sel] - 0.02) / 0.06, 0, 1)
            shade[sel] *= (0.85 + 0.3 * tile) * (np.where(line, 0.7, 1.0) * (1 - fade) + 0.94 * fade)
        sel = np.flatnonzero(pat == M.PAVING)
        if len(sel):
            ga, gb = a[sel] / 0.3, b[sel] / 0.3
            joint = ((ga - np.floor(ga)) < 0.06) | ((gb - np.floor(gb)) < 0.06)
            tile = _hash01(np.floor(ga), np.floor(gb))
            fade = np.clip((footprint[sel] - 0.01) / 0.04, 0, 1)
            shade[sel] *= (0.9 + 0.2 * tile) * (np.where(joint, 0.7, 1.0) * (1 - fade) + 0.965 * fade)
        # dirt towards the ground on facades
        low = np.flatnonzero(vertical & (xyz[:, 2] < 1.0) & ((pat == M.PLASTER) | (pat == M.BRICK)))
        shade[low] *= 0.85 + 0.15 * np.clip(xyz[low, 2], 0, 1)
        col *= np.clip(shade, 0.25, 2.0)[:, None]
        return col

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

    def _shadowed(self, lit, idx, hit_all, xyz, nrm, ndl, H, W, res, d, eye) -> np.ndarray:
        """(len(lit),) bool: the sun is hidden from these hit points (occlusion rays towards the sun).

        Above ``shadow_full_res_max_width`` the rays go from every second pixel in both directions and the
        answer is shared by the 2x2 block (4x fewer rays; shadow edges 1 px coarser, hidden by the blur)."""
        if W <= self.shadow_full_res_max_width:
            o = xyz[lit] + nrm[lit] * 0.03
            return self.vc.occluded(o, np.broadcast_to(self.sun, o.shape))
        sub = (np.arange(0, H, 2)[:, None] * W + np.arange(0, W, 2)[None, :]).ravel()
        sub = sub[hit_all[sub]]
        n = res["normal"][sub]
        dv = d[sub]
        n *= np.where(np.einsum("ij,ij->i", n, dv) > 0, -1.0, 1.0).astype(np.float32)[:, None]
        up = n @ self.sun > 0
        sub, n, dv = sub[up], n[up], dv[up]
        o = eye + res["t_hit"][sub, None] * dv + n * 0.03
        occ_full = np.zeros(H * W, bool)
        occ_full[sub] = self.vc.occluded(o, np.broadcast_to(self.sun, o.shape))
        blocks = occ_full.reshape(H, W)[::2, ::2]
        occ = np.repeat(np.repeat(blocks, 2, axis=0), 2, axis=1)[:H, :W].ravel()
        return occ[idx[lit]]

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
        eye = T_world_cam[:3, 3].astype(np.float32)
        res = self.vc.cast(np.broadcast_to(eye, d.shape), d)
        tri_all = res["triangle_id"]
        hit_all = tri_all >= 0
        idx = np.flatnonzero(hit_all)
        cls = np.full(H * W, NO_HIT_CLASS, np.uint8)
        img = np.empty((H * W, 3), np.float32)
        if len(idx) < H * W:
            miss = np.flatnonzero(~hit_all)
            img[miss] = sky_colour(d[miss], self.noise)
        if len(idx):
            tri = tri_all[idx]
            cls[idx] = self.vc.mesh.tri_class[tri]
            v = d[idx]
            xyz = eye + res["t_hit"][idx, None] * v
            nrm = res["normal"][idx]
            nv = np.einsum("ij,ij->i", nrm, v)
            nrm *= np.where(nv > 0, -1.0, 1.0).astype(np.float32)[:, None]  # face the camera
            fp = res["t_hit"][idx] / camera.fx / np.maximum(np.abs(nv), 0.15)
            alb = self.albedo(self.material[tri], xyz, nrm, v, tri, fp)
            ndl = nrm @ self.sun
            lit = np.flatnonzero(ndl > 0.0)
            if self.shadows and len(lit):
                lit = lit[~self._shadowed(lit, idx, hit_all, xyz, nrm, ndl, H, W, res, d, eye)]
            sun = np.zeros(len(tri), np.float32)
            sun[lit] = ndl[lit]
            amb = 0.42 + 0.18 * nrm[:, 2]
            alb *= amb[:, None] * _AMBIENT + (1.1 * sun)[:, None] * _SUN
            img[idx] = alb
        img = img.reshape(H, W, 3)
        exposure = self.exposure_for(float(img[::8, ::8].mean()), rng.normal(0, exposure_jitter))
        img = cv2.multiply(img, prep["vignette"], scale=exposure)
        np.clip(img, 0.0, 1.0, out=img)
        img = cv2.pow(img, 1 / 2.2)
        img = cv2.GaussianBlur(img, (0, 0), 0.6)
        dy, dx = rng.integers(0, 32, 2)
        noise = prep["noise"][dy:dy + H, dx:dx + W]
        sig = cv2.addWeighted(img, 255.0, noise, 1.5, 0.0)
        out = cv2.convertScaleAbs(cv2.scaleAdd(cv2.multiply(noise, img), 3.0, sig))
        cls = cls.reshape(H, W)
        return out, MASK_LUT[cls], cls


_AMBIENT = np.array([0.85, 0.9, 1.0], np.float32)
_MORTAR = np.array([0.62, 0.60, 0.56], np.float32)
#: fine and coarse noise strength per pattern
_K_FINE = np.full(32, 0.05, np.float32)
_K_COARSE = np.full(32, 0.04, np.float32)
for _p, _kf, _kc in ((M.PLASTER, 0.05, 0.06), (M.BRICK, 0.06, 0.04), (M.GLASS, 0.02, 0.1), (M.CAR_GLASS, 0.02, 0.1),
                     (M.ASPHALT, 0.18, 0.12), (M.FOLIAGE, 0.45, 0.25), (M.GRASS, 0.35, 0.2), (M.ROOF_FLAT, 0.2, 0.1),
                     (M.MARKING, 0.06, 0.1), (M.BARK, 0.3, 0.1)):
    _K_FINE[_p], _K_COARSE[_p] = _kf, _kc
_SUN = np.array([1.0, 0.95, 0.85], np.float32)

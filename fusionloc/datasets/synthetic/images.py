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
_MASK_LUT3 = MASK_LUT.reshape(1, 256, 3)  # for cv2.LUT on a 3-channel class image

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
        iu = ((az / (2 * np.pi) + 0.5) * n * 2).astype(np.intp) % n
        iv = (np.clip(el, 0, 1) * n * 0.7).astype(np.intp) % n
        iv *= n
        iv += iu
        cloud = np.clip(noise.ravel().take(iv) * 0.5 - 0.2, 0, 1)[:, None] * (el[:, None] > 0.02)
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
    """Renders photo-like images of a true world (mesh + per-triangle material codes).

    Speed (a 1232x1028 frame is 1.3 M pixels, the true world ~0.25 M triangles of which a frame sees a few
    thousand): whatever depends on the triangle alone (base colour, pattern, noise strengths, normal, texture
    axes) is a per-triangle table; each frame takes the rows of the triangles it sees, adds what depends on the
    pose (the normal turned to the camera, sky and sun light times colour) and renumbers its pixels into that
    small table, so that the per-pixel look-ups stay in cache.  Per pixel the shading runs on flat float32
    planes, a tile of rows at a time (``tile_px`` pixels) so that its temporaries stay in the cache: the shading
    is bound by memory traffic, not arithmetic.  Every table has one extra last row, the one a miss (triangle
    id -1) picks.  ``stage_s`` sums wall and CPU seconds per stage over the frames rendered (for bench/).

    nthreads: the ray caster's threads (0 = all cores; 1 where several processes render at once).
    """

    def __init__(self, mesh, material: np.ndarray, *, seed: int = 0, sun_azimuth_deg: float = 140.0,
                 sun_elevation_deg: float = 40.0, shadows: bool = True, nthreads: int = 0):
        self.vc = VirtualCamera(mesh)
        self.material = np.asarray(material, np.int32)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 99]))
        self.noise = _value_noise(rng, 256)
        self.noise_fine = rng.standard_normal((256, 256)).astype(np.float32)
        self._cells = rng.random(256 * 256, dtype=np.float32)
        az, el = np.deg2rad(sun_azimuth_deg), np.deg2rad(sun_elevation_deg)
        self.sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], np.float32)
        self.shadows = shadows
        self.seed = seed
        self.nthreads = int(nthreads)
        self.shadow_full_res_max_width = 800
        self.tile_px = 1 << 15  # pixels shaded at a time: their temporaries stay in the cache
        self._prep: dict = {}
        self._grid: dict = {}  # the pixels that cast shadow rays, per image size
        self.stage_s: dict[str, list[float]] = {}
        self.frames_rendered = 0
        self._tables(mesh)

    def _tables(self, mesh) -> None:
        """The per-triangle tables (T+1 rows, the last one for misses)."""
        v = np.asarray(mesh.vertices, np.float64)[mesh.triangles]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        add = lambda a, miss: np.concatenate([a, np.asarray(miss, a.dtype)[None]])  # noqa: E731
        self._n64 = add(n, np.zeros(3))
        self._plane = add(np.einsum("ij,ij->i", n, v[:, 0]), 0.0)  # n . x on the triangle's plane
        pat = (self.material // 100).astype(np.uint8)
        self._pat = add(pat, M.NONE)
        self._col = add(M.base_colour(self.material).astype(np.float32), np.zeros(3, np.float32))
        self._kf = add(_K_FINE[pat], 0.0)
        self._kc = add(_K_COARSE[pat], 0.0)
        self._cls = add(np.asarray(mesh.tri_class, np.uint8), NO_HIT_CLASS)
        # texture coordinates are linear in the hit point: a = x*A0 + y*A1 (along a facade, or x on the
        # ground), b = y*B0 + z*B1 (z up a facade, or y on the ground)
        vertical = np.abs(n[:, 2]) < 0.7
        hn = np.hypot(n[:, 0], n[:, 1]) + 1e-6
        tex = np.column_stack([np.where(vertical, -n[:, 1] / hn, 1.0), np.where(vertical, n[:, 0] / hn, 0.0),
                               np.where(vertical, 0.0, 1.0), np.where(vertical, 1.0, 0.0)]).astype(np.float32)
        self._texab = add(tex, np.zeros(4, np.float32))
        self._dirt = add(vertical & ((pat == M.PLASTER) | (pat == M.BRICK)), False)
        self._glass_var = add(_hash01(np.arange(len(pat)) // 2), 0.0)  # one variation per window pane
        self._seen = np.zeros(len(self._pat), bool)
        self._local = np.zeros(len(self._pat), np.intp)

    # ---------------------------------------------------------------------------------------- textures
    def _cell(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """A uniform 0-1 value per cell (i, j) of a grid (bricks, tiles, slabs), repeating every 256 cells."""
        k = i.astype(np.intp)
        k &= 255
        k <<= 8
        k |= j.astype(np.intp) & 255
        return self._cells.take(k)

    def _tex(self, a: np.ndarray, b: np.ndarray, scale: float, fine: bool = False) -> np.ndarray:
        """The 256 x 256 tiling noise at texel (b*scale, a*scale) (wrapping)."""
        n = self.noise_fine if fine else self.noise
        ia = (a * scale).astype(np.intp)  # intp: numpy's take converts any other index type first
        ia &= 255
        ib = (b * scale).astype(np.intp)
        ib &= 255
        ib <<= 8
        ib |= ia
        return n.ravel().take(ib)

    def _frame_tables(self, tri: np.ndarray, eye: np.ndarray) -> tuple[np.ndarray, dict]:
        """(the pixels' rows in this frame's table, the table): the seen triangles' static rows plus the normal
        facing the camera, sun (n.l, 0 if turned away), sky light and sun light per channel."""
        seen = self._seen
        seen[tri] = True  # a miss (-1) marks the last row
        vis = np.flatnonzero(seen)
        seen[vis] = False
        self._local[vis] = np.arange(len(vis))
        loc = self._local.take(tri)
        n = self._n64[vis]
        away = self._plane[vis] - n @ eye > 0  # the camera sees the back: turn the normal around
        nf = np.where(away[:, None], -n, n).astype(np.float32)
        ndl = np.maximum(nf @ self.sun, 0.0)
        ft = {"vis": vis, "nf": nf, "ndl": ndl, "l_amb": (0.42 + 0.18 * nf[:, 2])[:, None] * _AMBIENT,
              "l_sun": (1.1 * ndl)[:, None] * _SUN, "col": self._col[vis]}
        for k in ("pat", "kf", "kc", "texab", "dirt", "glass_var", "cls"):
            ft[k] = getattr(self, "_" + k)[vis]
        return loc, ft

    # ------------------------------------------------------------------------------------------ render
    def _prepare(self, camera: CameraModel) -> dict:
        prep = self._prep.get(camera)
        if prep is None:
            from fusionloc.render.camera import pixel_rays_cam

            H, W = camera.height, camera.width
            yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
            rr = ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / (0.25 * (W * W + H * H))
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, W, H]))
            noise = rng.standard_normal((H + 32, W + 32, 3), dtype=np.float32)
            # sensor: 255 * v + noise * (1.5 + 3 v) = v * gain + offset
            prep = {"rays": pixel_rays_cam(camera).reshape(-1, 1, 3).astype(np.float32),
                    "vignette": (1 - 0.25 * rr).ravel(),
                    "gain": 255.0 + 3.0 * noise, "offset": 1.5 * noise}
            self._prep = {camera: prep}
        return prep

    def _lit(self, loc, t, d, eye, ft, H, W) -> np.ndarray:
        """(H*W,) uint8, 0 where a surface facing the sun is in a cast shadow (occlusion rays to the sun).

        Above ``shadow_full_res_max_width`` the rays go from every second pixel in both directions and the
        answer is shared by the 2x2 block (4x fewer rays; shadow edges 1 px coarser, hidden by the blur)."""
        import open3d as o3d

        step = 1 if W <= self.shadow_full_res_max_width else 2
        rows, cols = np.arange(0, H, step), np.arange(0, W, step)
        grid = self._grid.get((H, W, step))
        if grid is None:
            grid = (rows[:, None] * W + cols[None, :]).ravel()
            self._grid = {(H, W, step): grid}
        sub = np.flatnonzero(ft["ndl"].take(loc.take(grid)) > 0)  # hit, and turned to the sun (a miss: n.l = 0)
        pix = grid.take(sub)
        lit_sub = np.ones(len(grid), np.uint8)
        if len(pix):
            rays = np.empty((len(pix), 6), np.float32)
            lp, tp = loc.take(pix), t.take(pix)
            for k in range(3):  # the hit point, 3 cm off the surface
                rays[:, k] = d[:, k].take(pix) * tp
                rays[:, k] += eye[k]
                rays[:, k] += 0.03 * ft["nf"][:, k].take(lp)
            rays[:, 3:] = self.sun
            occ = self.vc.scene.test_occlusions(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads).numpy()
            lit_sub[sub] = 1 - occ.astype(np.uint8)
        if step == 1:
            return lit_sub
        blocks = lit_sub.reshape(len(rows), 1, len(cols), 1)
        full = np.broadcast_to(blocks, (len(rows), 2, len(cols), 2)).reshape(2 * len(rows), 2 * len(cols))
        return np.ascontiguousarray(full[:H, :W]).ravel()

    def _shade(self, loc, t, d, lit, vignette, eye, ft, fx) -> np.ndarray:
        """(m,4) linear RGB(+pad) of m hit pixels (any slice of the frame; misses come out black): base colour
        and patterns x (sky + sun where lit) x texture shade x vignetting."""
        x, y, z = (np.multiply(d[:, k], t) for k in range(3))
        x += eye[0]
        y += eye[1]
        z += eye[2]
        ab = ft["texab"]
        a = ab[:, 0].take(loc)
        a *= x
        a += ab[:, 1].take(loc) * y
        b = ab[:, 2].take(loc)
        b *= y
        b += ab[:, 3].take(loc) * z
        shade = ft["kf"].take(loc) * self._tex(a, b, 35.0, fine=True)
        shade += ft["kc"].take(loc) * self._tex(a, b, 1.5)
        shade += 1.0
        pat = ft["pat"].take(loc)

        def footprint(sel):  # metres a pixel covers on the surface: fine patterns fade out below a pixel
            nv = np.abs(np.einsum("ij,ij->i", ft["nf"].take(loc[sel], axis=0), d[sel]))
            return t[sel] / fx / np.maximum(nv, 0.15)

        # patterns that change the colour: colour = alpha * base colour + an added colour (mortar, reflection)
        special = []  # (pixels, alpha, added colour (m,4))
        sel = np.flatnonzero(pat == M.BRICK)
        if len(sel):
            bs, as_ = b[sel] / 0.075, a[sel]
            row = np.floor(bs)
            sb = (as_ + (row % 2) * 0.12) / 0.25
            col_i = np.floor(sb)
            mortar = (bs - row < 0.16) | (sb - col_i < 0.06)
            h = 0.82 + 0.36 * self._cell(row, col_i)
            fade = np.clip((footprint(sel) - 0.008) / 0.04, 0, 1)  # mortar 1.2 cm, courses 7.5 cm
            # brick h*col and mortar, fading to 0.8 brick + 0.2 mortar where the joints get thinner than a pixel
            alpha = np.where(mortar, 0.8 * fade, 1 - 0.2 * fade) * h
            special.append((sel, alpha, np.where(mortar, 1 - 0.8 * fade, 0.2 * fade)[:, None] * _MORTAR4))
        sel = np.flatnonzero((pat == M.GLASS) | (pat == M.CAR_GLASS))
        if len(sel):
            v, n = d[sel], ft["nf"].take(loc[sel], axis=0)
            r = v - 2 * np.einsum("ij,ij->i", v, n)[:, None] * n
            var = ft["glass_var"].take(loc[sel])
            refl = np.zeros((len(sel), 4), np.float32)
            refl[:, :3] = (0.45 * (0.5 + 0.5 * var))[:, None] * sky_colour(r)
            special.append((sel, 0.7 + 0.6 * var, refl))
        sel = np.flatnonzero(pat == M.ROOF_TILE)
        if len(sel):
            zz = b[sel] / 0.16
            line = (zz - np.floor(zz)) < 0.2
            tile = self._cell(np.floor(zz), np.floor(a[sel] / 0.3))
            fade = np.clip((footprint(sel) - 0.02) / 0.06, 0, 1)
            shade[sel] *= (0.85 + 0.3 * tile) * (np.where(line, 0.7, 1.0) * (1 - fade) + 0.94 * fade)
        sel = np.flatnonzero(pat == M.PAVING)
        if len(sel):
            ga, gb = a[sel] / 0.3, b[sel] / 0.3
            joint = ((ga - np.floor(ga)) < 0.06) | ((gb - np.floor(gb)) < 0.06)
            tile = self._cell(np.floor(ga), np.floor(gb))
            fade = np.clip((footprint(sel) - 0.01) / 0.04, 0, 1)
            shade[sel] *= (0.9 + 0.2 * tile) * (np.where(joint, 0.7, 1.0) * (1 - fade) + 0.965 * fade)
        # dirt towards the ground on facades
        low = ft["dirt"].take(loc)
        low &= z < 1.0
        low = np.flatnonzero(low)
        shade[low] *= 0.85 + 0.15 * np.clip(z[low], 0, 1)
        np.clip(shade, 0.25, 2.0, out=shade)
        shade *= vignette  # the lens' vignetting, here where it is one value per pixel

        # colour x light x shade from one look-up in the (seen triangles, lit) table
        key = loc * 2
        key += lit
        shade_added = []
        for sel, alpha, _ in special:
            sh = shade[sel]
            shade_added.append(sh)
            shade[sel] = sh * alpha
        img4 = ft["lin"].view(np.complex128).ravel().take(key).view(np.float32).reshape(-1, 4)
        img4 *= shade[:, None]
        light = ft["light"].view(np.complex128).ravel()
        for (sel, _, added), sh in zip(special, shade_added):
            lk = light.take(key[sel]).view(np.float32).reshape(-1, 4)
            lk *= added
            lk *= sh[:, None]
            img4[sel] += lk
        return img4

    def _tick(self, name: str, t0: tuple[float, float]) -> tuple[float, float]:
        import time

        t1 = (time.perf_counter(), time.process_time())
        acc = self.stage_s.setdefault(name, [0.0, 0.0])
        acc[0] += t1[0] - t0[0]
        acc[1] += t1[1] - t0[1]
        return t1

    def exposure_for(self, mean_linear: float, jitter: float) -> float:
        """Auto exposure towards a mean of 0.42, with a per-frame jitter (log-normal factor)."""
        return 0.42 / max(mean_linear, 1e-3) ** 0.85 * float(np.exp(jitter))

    def render(self, camera: CameraModel, T_world_cam: np.ndarray, rng: np.random.Generator | None = None,
               exposure_jitter: float = 0.06) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(image (H,W,3) uint8 RGB, mask (H,W,3) uint8 Cityscapes RGB, surface class (H,W) uint8).

        ``rng`` draws this frame's exposure jitter and noise offset (seed it per frame for determinism)."""
        import time

        import cv2
        import open3d as o3d

        t0 = (time.perf_counter(), time.process_time())
        rng = rng or np.random.default_rng(0)
        prep = self._prepare(camera)
        H, W = camera.height, camera.width
        T_world_cam = np.asarray(T_world_cam, np.float64)
        eye64 = T_world_cam[:3, 3]
        eye = eye64.astype(np.float32)
        # the (N,6) ray buffer [eye, R ray] in one pass (numpy's matmul into a strided view is 10x slower)
        m = np.zeros((6, 4), np.float32)
        m[:3, 3] = eye
        m[3:, :3] = T_world_cam[:3, :3]
        buf = cv2.transform(prep["rays"], m)
        res = self.vc.scene.cast_rays(o3d.core.Tensor.from_numpy(buf.reshape(-1, 6)), nthreads=self.nthreads)
        # INVALID_ID reads as -1, the miss row; intp, as numpy's take converts other index types on every call
        tri = res["primitive_ids"].numpy().view(np.int32).reshape(-1).astype(np.intp)
        t = res["t_hit"].numpy().reshape(-1)
        t0 = self._tick("cast", t0)

        loc, ft = self._frame_tables(tri, eye64)
        miss = np.flatnonzero(tri < 0)
        t[miss] = 0.0
        d = buf.reshape(-1, 6)[:, 3:]
        lit = self._lit(loc, t, d, eye, ft, H, W) if self.shadows else np.ones(H * W, np.uint8)
        t0 = self._tick("shadow", t0)

        # the shading, in tiles of rows whose temporaries stay in the cache (it is bound by memory traffic)
        nv = len(ft["vis"])
        light = np.zeros((nv, 2, 4), np.float32)  # per (seen triangle, lit): sky + sun light
        light[:, 0, :3] = ft["l_amb"]
        light[:, 1, :3] = ft["l_amb"] + ft["l_sun"]
        ft["light"] = light
        ft["lin"] = light * np.concatenate([ft["col"], np.zeros((nv, 1), np.float32)], axis=1)[:, None, :]
        vig = prep["vignette"]
        # metering first, on the pixels of every 8th row and column: the exposure clips the tiles
        samp = (np.arange(0, H, 8)[:, None] * W + np.arange(0, W, 8)[None, :]).ravel()
        s4 = self._shade(loc[samp], t[samp], d[samp], lit[samp], np.ones(len(samp), np.float32), eye, ft,
                         camera.fx)
        sm = np.flatnonzero(tri.take(samp) < 0)
        if len(sm):
            s4[sm, :3] = sky_colour(d[samp[sm]], self.noise)
        exposure = self.exposure_for(float(s4[:, :3].mean()), rng.normal(0, exposure_jitter))
        # min(e v, 1) ^ (1/2.2) = e ^ (1/2.2) min(v, 1/e) ^ (1/2.2): the exposure e goes into the sensor gain
        clip = 1.0 / exposure
        img = np.empty((H * W, 3), np.float32)
        step = max(2, self.tile_px // W) * W
        for p0 in range(0, H * W, step):
            p1 = min(p0 + step, H * W)
            sl = slice(p0, p1)
            t4 = self._shade(loc[sl], t[sl], d[sl], lit[sl], vig[sl], eye, ft, camera.fx)
            m0, m1 = np.searchsorted(miss, (p0, p1))
            if m1 > m0:
                mi = miss[m0:m1]
                t4[mi - p0, :3] = sky_colour(d[mi], self.noise) * vig[mi, None]
            rgb = cv2.cvtColor(t4.reshape(-1, 1, 4), cv2.COLOR_RGBA2RGB)
            cv2.threshold(rgb, clip, clip, cv2.THRESH_TRUNC, dst=rgb)  # all values are >= 0
            img[sl] = cv2.pow(rgb, 1 / 2.2).reshape(-1, 3)
        t0 = self._tick("shade", t0)
        img = img.reshape(H, W, 3)
        img = cv2.GaussianBlur(img, (3, 3), 0.6)  # the taps 2 px off would weigh 0.3 %
        dy, dx = rng.integers(0, 32, 2)
        out = cv2.add(cv2.multiply(img, prep["gain"][dy:dy + H, dx:dx + W], scale=exposure ** (1 / 2.2)),
                      prep["offset"][dy:dy + H, dx:dx + W], dtype=cv2.CV_8U)
        t0 = self._tick("compose", t0)
        cls = ft["cls"].take(loc).reshape(H, W)
        mask = cv2.LUT(cv2.merge([cls, cls, cls]), _MASK_LUT3)
        self._tick("mask", t0)
        self.frames_rendered += 1
        return out, mask, cls


_AMBIENT = np.array([0.85, 0.9, 1.0], np.float32)
_MORTAR = np.array([0.62, 0.60, 0.56], np.float32)
_MORTAR4 = np.append(_MORTAR, np.float32(0))
#: fine and coarse noise strength per pattern
_K_FINE = np.full(32, 0.05, np.float32)
_K_COARSE = np.full(32, 0.04, np.float32)
for _p, _kf, _kc in ((M.PLASTER, 0.05, 0.06), (M.BRICK, 0.06, 0.04), (M.GLASS, 0.02, 0.1), (M.CAR_GLASS, 0.02, 0.1),
                     (M.ASPHALT, 0.18, 0.12), (M.FOLIAGE, 0.45, 0.25), (M.GRASS, 0.35, 0.2), (M.ROOF_FLAT, 0.2, 0.1),
                     (M.MARKING, 0.06, 0.1), (M.BARK, 0.3, 0.1)):
    _K_FINE[_p], _K_COARSE[_p] = _kf, _kc
_SUN = np.array([1.0, 0.95, 0.85], np.float32)

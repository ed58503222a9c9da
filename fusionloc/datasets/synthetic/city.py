"""A seeded synthetic city: one description, three geometries (LoD2 model, LoD3 model, true world).

The description (:class:`CitySpec`) is a street route (straight and curved segments, cross streets at
intersections) lined with blocks of buildings (:class:`BuildingSpec`: rectangular footprint along the street,
height, roof flat/gabled/hipped, window grids and doors per facade, balconies, underpasses).  From it, in
facades.py:

- ``lod2(spec)``: walls, roofs and ground surfaces without openings (an underpass is filled solid);
- ``lod3(spec)``: walls with openings as interior rings, Window/Door surfaces set back by a reveal with the
  reveal faces as wall polygons, balconies as installations, underpasses through the ground floor;
- the true world (world.py) builds LoD3 from a copy of the spec whose walls deviate by decimetres.

Footprints are counter-clockwise seen from above; edge 0 is the street front, edges 1 and 3 the sides,
edge 2 the back.  Facade coordinates: u along the edge from its first corner, v up from the building's base.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict
from scipy.spatial import cKDTree

from fusionloc.datasets.synthetic import materials as M

Z_UP = np.array([0.0, 0.0, 1.0])
SIDEWALK_Z = 0.12  # kerb height; buildings stand on the sidewalk level


class CityConfig(BaseModel):
    """The knobs of one city preset (lengths in metres)."""

    model_config = ConfigDict(extra="forbid")

    description: str = ""
    lod3_left: bool = True       # buildings left of the driving direction have a LoD3 model
    lod3_right: bool = True      # ... right of it
    lane_width: float = 3.0
    lanes_per_direction: int = 2
    parking_width: float = 2.0
    sidewalk_width: float = 3.0
    setback: tuple[float, float] = (0.0, 0.6)     # building line behind the sidewalk edge
    gap_prob: float = 0.3                         # chance of a gap between neighbours
    gap: tuple[float, float] = (1.5, 5.0)
    frontage: tuple[float, float] = (9.0, 20.0)   # building length along the street
    depth: tuple[float, float] = (10.0, 15.0)
    floors: tuple[int, int] = (3, 6)
    roof_probs: tuple[float, float, float] = (0.4, 0.4, 0.2)  # flat, gabled, hipped
    underpass_prob: float = 0.12
    balcony_prob: float = 0.35
    window_detail: bool = True   # LoD3 windows at all (False: plain block facades in the true world too)
    cross_street_spacing: tuple[float, float] = (70.0, 130.0)
    curve_radius: tuple[float, float] = (50.0, 140.0)
    curve_angle_deg: tuple[float, float] = (15.0, 45.0)
    straight: tuple[float, float] = (60.0, 140.0)
    trees: float = 0.03          # trees per metre of sidewalk
    parked_cars: float = 0.06    # cars per metre of parking strip
    poles: float = 1 / 30.0      # street lights per metre
    traffic_lights: bool = False  # at the stop lines (off: the shared test drives predate them)
    square: bool = False         # open square: large setback, sparse buildings, trees on the plaza


PRESETS: dict[str, CityConfig] = {
    "canyon": CityConfig(description="street canyon, LoD3 on both sides (the default)"),
    "one_side": CityConfig(description="street canyon, LoD3 on the left side only, LoD2 on the right",
                           lod3_right=False),
    "lod2_blocks": CityConfig(description="blocks with LoD2 models only (no LoD3 available)",
                              lod3_left=False, lod3_right=False, underpass_prob=0.0),
    "square": CityConfig(description="open squares: few, distant buildings, trees on the plaza",
                         setback=(18.0, 35.0), gap_prob=1.0, gap=(10.0, 30.0), trees=0.06, square=True,
                         underpass_prob=0.0),
}


# ------------------------------------------------------------------------------------------------- route
@dataclass
class Route:
    """A street centreline sampled every ``ds`` metres, with the cross streets that meet it."""

    s: np.ndarray          # (N,) arc length
    xy: np.ndarray         # (N,2)
    heading: np.ndarray    # (N,) radians from east, counter-clockwise
    curvature: np.ndarray  # (N,) 1/m, positive = left turn
    intersections: list[float] = field(default_factory=list)  # s of each cross street

    def at(self, s) -> tuple[np.ndarray, np.ndarray]:
        """(xy (...,2), heading (...)) at arc length s (clamped)."""
        s = np.clip(np.asarray(s, float), self.s[0], self.s[-1])
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        h = np.interp(s, self.s, np.unwrap(self.heading))
        return np.stack([x, y], axis=-1), h

    def frame(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(point, tangent, left normal) at s."""
        p, h = self.at(s)
        t = np.stack([np.cos(h), np.sin(h)], axis=-1)
        n = np.stack([-np.sin(h), np.cos(h)], axis=-1)
        return p, t, n

    @property
    def length(self) -> float:
        return float(self.s[-1])


def make_route(rng: np.random.Generator, length: float, cfg: CityConfig, ds: float = 0.5,
               start_heading: float = 0.0) -> Route:
    """Straight segments joined by circular arcs from the origin, heading ``start_heading`` (rad from east,
    counter-clockwise) at the start and kept within +-70 deg of it (no loops)."""
    kappa = []
    total = 0.0
    heading = 0.0
    first = True
    while total < length:
        L = rng.uniform(*cfg.straight) if not first else rng.uniform(70.0, 110.0)
        first = False
        n = int(L / ds)
        kappa += [0.0] * n
        total += n * ds
        if total >= length:
            break
        R = rng.uniform(*cfg.curve_radius)
        ang = np.deg2rad(rng.uniform(*cfg.curve_angle_deg))
        sgn = rng.choice([-1.0, 1.0])
        if abs(heading + sgn * ang) > np.deg2rad(70):
            sgn = -sgn
        heading += sgn * ang
        n = int(R * ang / ds)
        kappa += [sgn / R] * n
        total += n * ds
    kappa = np.asarray(kappa[: int(length / ds) + 1] or [0.0])
    s = np.arange(len(kappa)) * ds
    h = start_heading + np.concatenate([[0.0], np.cumsum(kappa[:-1] * ds)])
    xy = np.zeros((len(s), 2))
    xy[1:, 0] = np.cumsum(np.cos(h[:-1] + 0.5 * kappa[:-1] * ds) * ds)
    xy[1:, 1] = np.cumsum(np.sin(h[:-1] + 0.5 * kappa[:-1] * ds) * ds)
    # intersections on straight stretches, well apart
    inter = []
    s_next = rng.uniform(35.0, 60.0)
    while s_next < s[-1] - 20:
        i = int(s_next / ds)
        lo, hi = max(0, i - int(15 / ds)), min(len(s), i + int(15 / ds))
        if np.all(kappa[lo:hi] == 0.0):
            inter.append(float(s[i]))
            s_next += rng.uniform(*cfg.cross_street_spacing)
        else:
            s_next += 5.0
    return Route(s=s, xy=xy, heading=h, curvature=kappa, intersections=inter)


# ---------------------------------------------------------------------------------------------- buildings
@dataclass
class Opening:
    kind: str  # "window" | "door" | "shop"
    u0: float
    u1: float
    v0: float
    v1: float


@dataclass
class Balcony:
    u0: float
    u1: float
    v: float       # floor level (slab bottom) above the base
    depth: float


@dataclass
class BuildingSpec:
    id: str
    c0: np.ndarray       # (2,) front-left corner
    e: np.ndarray        # (2,) unit vector along the front
    length: float        # along e
    depth: float         # along d = rot90ccw(e), away from the street
    height: float        # eaves height above the base
    roof: str            # flat | gabled | hipped
    roof_height: float
    lod3: bool           # a LoD3 model exists for it
    side: int            # +1 left of the route, -1 right
    s: float             # arc length of the route at its front middle
    openings: dict[int, list[Opening]] = field(default_factory=dict)  # per footprint edge
    balconies: list[Balcony] = field(default_factory=list)
    underpass: tuple[float, float, float] | None = None  # (u0, u1, height) on the front edge
    reveal: float = 0.2
    base_z: float = SIDEWALK_Z
    wall_mat: int = M.mat(M.PLASTER, 0)
    roof_mat: int = M.mat(M.ROOF_TILE, 0)
    frame_mat: int = M.mat(M.FRAME, 0)
    floor_heights: list[float] = field(default_factory=list)

    @property
    def d(self) -> np.ndarray:
        return np.array([-self.e[1], self.e[0]])

    def corners(self) -> np.ndarray:
        c0 = np.asarray(self.c0, float)
        c1 = c0 + self.length * self.e
        return np.array([c0, c1, c1 + self.depth * self.d, c0 + self.depth * self.d])


@dataclass
class CitySpec:
    seed: int
    preset: str
    config: CityConfig
    route: Route
    buildings: list[BuildingSpec]
    crs: str = "EPSG:25832"
    origin: np.ndarray = field(default_factory=lambda: np.array([691000.0, 5335000.0, 520.0]))

    @property
    def half_road(self) -> float:
        c = self.config
        return c.lanes_per_direction * c.lane_width + c.parking_width

    @property
    def building_line(self) -> float:
        return self.half_road + self.config.sidewalk_width


def _convex_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.05) -> bool:
    """Separating-axis test of two convex 2D polygons (shrunk by ``margin``)."""
    for poly in (a, b):
        for i in range(len(poly)):
            edge = poly[(i + 1) % len(poly)] - poly[i]
            n = np.array([-edge[1], edge[0]])
            n /= np.linalg.norm(n) + 1e-12
            pa, pb = a @ n, b @ n
            if pa.max() - margin <= pb.min() or pb.max() - margin <= pa.min():
                return False
    return True


def _facade_openings(rng, length, floor_z, floor_h, *, ground_shop, door, exclude=None, with_windows=True):
    """A window grid (and a door, shop windows) on one facade of length ``length``."""
    out: list[Opening] = []
    if not with_windows or length < 3.0:
        return out
    spacing = rng.uniform(2.5, 3.4)
    ncol = max(1, int((length - 0.8) / spacing))
    margin = (length - ncol * spacing) / 2
    ww = min(rng.uniform(1.0, 1.45), spacing - 0.7)
    wh = rng.uniform(1.3, 1.7)
    centres = margin + spacing * (np.arange(ncol) + 0.5)
    door_col = int(rng.integers(ncol)) if door else -1

    def blocked(u0, u1):
        return exclude is not None and u1 > exclude[0] - 0.4 and u0 < exclude[1] + 0.4

    for k, (z, h) in enumerate(zip(floor_z, floor_h)):
        for j, uc in enumerate(centres):
            if k == 0:
                if j == door_col:
                    dw = min(1.3, spacing - 0.6)
                    o = Opening("door", uc - dw / 2, uc + dw / 2, 0.1, min(2.4, h - 0.5))
                elif ground_shop:
                    sw = spacing - 0.6
                    o = Opening("shop", uc - sw / 2, uc + sw / 2, 0.5, h - 0.6)
                else:
                    o = Opening("window", uc - ww / 2, uc + ww / 2, z + 1.0, z + 1.0 + wh)
            else:
                o = Opening("window", uc - ww / 2, uc + ww / 2, z + 0.9, min(z + 0.9 + wh, z + h - 0.3))
            if not blocked(o.u0, o.u1):
                out.append(o)
    return out


def _make_building(rng, cfg: CityConfig, bid: str, c0, e, L, D, side, s, lod3, exposed_sides) -> BuildingSpec:
    nfl = int(rng.integers(cfg.floors[0], cfg.floors[1] + 1))
    g_h = rng.uniform(3.6, 4.3)
    f_h = rng.uniform(2.9, 3.3)
    floor_h = [g_h] + [f_h] * (nfl - 1)
    floor_z = list(np.concatenate([[0.0], np.cumsum(floor_h)[:-1]]))
    H = float(sum(floor_h))
    roof = str(rng.choice(["flat", "gabled", "hipped"], p=np.asarray(cfg.roof_probs) / sum(cfg.roof_probs)))
    if roof == "hipped" and L < D + 1:
        roof = "gabled"
    pitch = np.deg2rad(rng.uniform(28, 45))
    rh = 0.0 if roof == "flat" else float(D / 2 * np.tan(pitch))
    b = BuildingSpec(id=bid, c0=np.asarray(c0, float), e=np.asarray(e, float), length=float(L), depth=float(D),
                     height=H, roof=roof, roof_height=rh, lod3=lod3, side=side, s=s,
                     reveal=float(rng.uniform(0.1, 0.3)), floor_heights=floor_h)
    brick = rng.random() < 0.3
    b.wall_mat = M.mat(M.BRICK if brick else M.PLASTER, int(rng.integers(M.N_VARIANTS)))
    b.roof_mat = M.mat(M.ROOF_FLAT if roof == "flat" else M.ROOF_TILE, int(rng.integers(M.N_VARIANTS)))
    b.frame_mat = M.mat(M.FRAME, int(rng.integers(M.N_VARIANTS)))
    if cfg.underpass_prob > 0 and L >= 12 and rng.random() < cfg.underpass_prob:
        w = rng.uniform(3.5, 4.5)
        u0 = rng.uniform(2.0, L - 2.0 - w)
        b.underpass = (float(u0), float(u0 + w), float(min(g_h - 0.3, rng.uniform(3.3, 3.9))))
    shop = rng.random() < 0.5
    ex = b.underpass[:2] if b.underpass else None
    wd = cfg.window_detail
    b.openings[0] = _facade_openings(rng, L, floor_z, floor_h, ground_shop=shop, door=True, exclude=ex,
                                     with_windows=wd)
    ex_back = (L - b.underpass[1], L - b.underpass[0]) if b.underpass else None
    b.openings[2] = _facade_openings(rng, L, floor_z, floor_h, ground_shop=False, door=rng.random() < 0.5,
                                     exclude=ex_back, with_windows=wd)
    for edge, exposed in zip((1, 3), exposed_sides):
        if exposed:
            b.openings[edge] = _facade_openings(rng, D, floor_z, floor_h, ground_shop=False, door=False,
                                                with_windows=wd)
    if wd and rng.random() < cfg.balcony_prob and nfl >= 3:
        wins = [o for o in b.openings[0] if o.kind == "window" and o.v0 > floor_h[0]]
        cols = sorted({round((o.u0 + o.u1) / 2, 3) for o in wins})
        if cols:
            chosen = [c for c in cols if rng.random() < 0.5] or cols[:1]
            dep = rng.uniform(1.0, 1.4)
            for o in wins:
                uc = round((o.u0 + o.u1) / 2, 3)
                if uc in chosen:
                    fz = max(z for z in floor_z if z < o.v0)
                    half = (o.u1 - o.u0) / 2 + 0.6
                    b.balconies.append(Balcony(max(0.2, uc - half), min(L - 0.2, uc + half), fz, dep))
    return b


def generate_city(seed: int = 0, preset: str = "canyon", length: float = 300.0, s_max: float | None = None,
                  heading_deg: float = 0.0) -> CitySpec:
    """The city description along a route of ``length`` metres, buildings up to arc length ``s_max``
    (deterministic for a seed; the route depends only on seed, preset, length and ``heading_deg``, its
    direction at the start, degrees from east counter-clockwise)."""
    if preset not in PRESETS:
        from fusionloc.errors import ConfigError

        raise ConfigError(f"unknown preset '{preset}' (have {', '.join(PRESETS)})")
    cfg = PRESETS[preset]
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7331]))
    route = make_route(rng, length, cfg, start_heading=float(np.deg2rad(heading_deg)))
    spec = CitySpec(seed=seed, preset=preset, config=cfg, route=route, buildings=[])
    bl = spec.building_line
    # street centrelines with their clearances, for the collision test
    pts, clear = [route.xy], [np.full(len(route.xy), bl - 1.0)]
    cross_half = 7.5
    for si in route.intersections:
        p, t, n = route.frame(si)
        a = np.arange(-80.0, 80.01, 1.0)
        pts.append(p + a[:, None] * n)
        clear.append(np.full(len(a), cross_half))
    pts = np.concatenate(pts)
    clear = np.concatenate(clear)
    tree = cKDTree(pts)

    def collides(corners) -> bool:
        samples = [corners]
        for i in range(4):
            a, b = corners[i], corners[(i + 1) % 4]
            k = max(2, int(np.linalg.norm(b - a) / 1.5))
            samples.append(a + np.linspace(0, 1, k)[:, None] * (b - a))
        sp = np.concatenate(samples)
        hits = tree.query_ball_point(sp, r=float(clear.max()))
        for q, idx in zip(sp, hits):
            if idx and np.any(np.linalg.norm(pts[idx] - q, axis=1) < clear[idx]):
                return True
        return False

    count = 0
    for side in (+1, -1):
        lod3 = cfg.lod3_left if side > 0 else cfg.lod3_right
        placed: list[np.ndarray] = []
        s = -5.0
        prev_gap = True
        s_stop = route.length if s_max is None else min(route.length, s_max)
        while s < s_stop - 8:
            L = rng.uniform(*cfg.frontage)
            D = rng.uniform(*cfg.depth)
            off = bl + rng.uniform(*cfg.setback)
            if s < 0:
                s = 0.0
            p0, _, n0 = route.frame(s)
            p1, _, n1 = route.frame(s + L)
            a = p0 + side * off * n0
            bpt = p1 + side * off * n1
            chord = bpt - a
            Lc = float(np.linalg.norm(chord))
            if Lc < 5:
                s += 2.0
                continue
            e = chord / Lc if side > 0 else -chord / Lc
            c0 = a if side > 0 else bpt
            d = np.array([-e[1], e[0]])
            corners = np.array([c0, c0 + Lc * e, c0 + Lc * e + D * d, c0 + D * d])
            if collides(corners) or any(_convex_overlap(corners, q) for q in placed[-4:]):
                s += 1.0
                prev_gap = True
                continue
            gap_after = rng.random() < cfg.gap_prob
            exposed = (gap_after, prev_gap) if side > 0 else (prev_gap, gap_after)
            bid = f"B{count:04d}"
            count += 1
            spec.buildings.append(_make_building(rng, cfg, bid, c0, e, Lc, D, side, s + L / 2, lod3, exposed))
            placed.append(corners)
            s += L + (rng.uniform(*cfg.gap) if gap_after else 0.02)
            prev_gap = gap_after
    return spec


def perturbed(spec: BuildingSpec, rng: np.random.Generator, sigma: float = 0.1) -> BuildingSpec:
    """The same building as built: walls off the model by decimetres (a model generalises), height too."""
    b = copy.deepcopy(spec)
    clip = lambda x: float(np.clip(x, -2.5 * sigma, 2.5 * sigma))  # noqa: E731
    df, db, dl, dr = (clip(rng.normal(0, sigma)) for _ in range(4))
    ang = rng.normal(0, np.deg2rad(0.3))
    c, s_ = np.cos(ang), np.sin(ang)
    e = np.array([c * b.e[0] - s_ * b.e[1], s_ * b.e[0] + c * b.e[1]])
    d = np.array([-e[1], e[0]])
    b.c0 = b.c0 + df * d - dl * e
    b.e = e
    b.length = b.length + dl + dr
    b.depth = b.depth - df + db
    b.height = b.height + clip(rng.normal(0, 1.5 * sigma))
    for k in b.openings:
        for o in b.openings[k]:
            if k in (0, 2):
                shift = dl if k == 0 else dr
                o.u0 += shift
                o.u1 += shift
    for bal in b.balconies:
        bal.u0 += dl
        bal.u1 += dl
    if b.underpass:
        b.underpass = (b.underpass[0] + dl, b.underpass[1] + dl, b.underpass[2])
    return b

"""The synthetic world: a seeded city (LoD2 + LoD3 models), a richer true world, a drive through it with
photo-like images, masks, true poses and urban GNSS, written as a drive folder (fusionloc.datasets.drive).

    simulate_drive(out_dir, preset="canyon", frames=60, seed=0, width=616, height=514, rate_hz=2.0) -> Path

Besides the drive folder proper (fusionloc.datasets.drive) a simulated drive holds the truth behind it:
models/lod{2,3}.city.json (CityJSON copies of the CityGML models), gnss_truth.csv (t, error x/y/z, outlier,
valid, hidden_sky per GNSS epoch, also the epochs without a fix) and camera_reference.tum (T_world_cam at the
frame times); manifest meta names them and records preset, error model, stops, sun and sizes.

Modules: city (description, LoD2/LoD3), world (true world), images (photo renderer), trajectory (drive and
mount), gnss (urban error model), geom/materials (polygons, meshes, material codes).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

__all__ = ["PRESETS", "CityConfig", "CitySpec", "generate_city", "lod2", "lod3", "simulate_drive", "default_camera"]

log = logging.getLogger("fusionloc.synthetic")

_LAZY = {"PRESETS", "CityConfig", "CitySpec", "generate_city", "lod2", "lod3"}


def __getattr__(name):  # keep `import fusionloc.datasets.synthetic` light for the CLI
    if name in _LAZY:
        from fusionloc.datasets.synthetic import city, facades

        return getattr(facades if name in ("lod2", "lod3") else city, name)
    raise AttributeError(name)

#: seconds per stage of the last simulate_drive call (for bench/simulate.py)
LAST_TIMING: dict[str, float] = {}


def default_camera(width: int = 616, height: int = 514, dist=(0.0, 0.0, 0.0, 0.0, 0.0)):
    """A ~65 deg horizontal field of view pinhole, principal point at the image centre."""
    from fusionloc.types import CameraModel

    f = 0.8 * width
    return CameraModel(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0, tuple(float(x) for x in dist))


def simulate_drive(out_dir, preset: str = "canyon", frames: int = 60, seed: int = 0, width: int = 616,
                   height: int = 514, rate_hz: float = 2.0, *, mount: str = "forward", gnss_rate_hz: float = 5.0,
                   distortion=(0.0, 0.0, 0.0, 0.0, 0.0), gnss_model=None, write_cityjson: bool = True,
                   progress: bool = False, workers: int = 0, image_format: str = "png",
                   tile_size_m: float | None = None, heading_deg: float = 0.0) -> Path:
    """Simulate a drive and write it as a drive folder; returns the folder.  Deterministic for a seed
    (whatever ``workers``: each frame's noise and exposure jitter are seeded by the frame index).

    workers: processes rendering the frames (0 = as many as CPUs, up to 4, for big drives; 1 = in process).
      With several, each casts on one thread and encodes its own images; they start while this process builds
      the true world, and render while it writes the city models and the GNSS.
    image_format: "png" (lossless, default; fast zlib settings, see _png_params) or "jpg" (quality 92: 7x
    smaller, ~35 ms a frame less to write); masks are always PNG.
    tile_size_m: also write the city as tiles of this size (models/tiles/lod{2,3}: CityGML;
      models/tiles/lod{2,3}_json: gzipped CityJSON), listed under meta["tiles"].
    heading_deg: the route's direction at the drive's start (degrees from east, counter-clockwise): the same
      city turned, so that a run's first frames do not start along an axis of the local frame.
    """
    from fusionloc.citymodel.writers import write_citygml
    from fusionloc.citymodel.writers import write_cityjson as _write_cityjson
    from fusionloc.datasets.drive import write_drive_tables
    from fusionloc.datasets.synthetic.city import PRESETS, generate_city
    from fusionloc.datasets.synthetic.facades import lod2, lod3
    from fusionloc.datasets.synthetic.geom import buildings_to_mesh
    from fusionloc.datasets.synthetic.gnss import GnssErrorModel, antenna_positions, hidden_sky_fraction, simulate_gnss
    from fusionloc.datasets.synthetic.trajectory import camera_mount, plan_drive
    from fusionloc.datasets.synthetic.world import build_true_world
    from fusionloc.errors import ConfigError
    from fusionloc.render import VirtualCamera

    if preset not in PRESETS:
        raise ConfigError(f"unknown preset '{preset}' (have {', '.join(PRESETS)})")
    if frames < 1 or width < 16 or height < 16 or rate_hz <= 0:
        raise ConfigError("simulate: frames >= 1, width/height >= 16 and rate_hz > 0 are required")
    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = PRESETS[preset]
    duration = (frames - 1) / rate_hz
    rng_drive = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    # the route first (long enough), the drive on it, then the city only where the drive goes
    route_len = 25.0 + duration * 10.5 + 120.0
    spec_route = generate_city(seed, preset, length=route_len, s_max=0.0, heading_deg=heading_deg)
    plan = plan_drive(spec_route.route, cfg, rng_drive, max(duration, 0.5))
    s_end = float(plan.s.max())
    spec = generate_city(seed, preset, length=route_len, s_max=s_end + 60.0, heading_deg=heading_deg)
    T_body_cam, lever = camera_mount(mount, rng=rng_drive)
    camera = default_camera(width, height, distortion)

    ext = {"png": "png", "jpg": "jpg", "jpeg": "jpg"}.get(image_format.lower())
    if ext is None:
        raise ConfigError(f"simulate: image_format must be 'png' or 'jpg', not '{image_format}'")
    if workers <= 0:
        workers = min(_n_cpus(), 4) if frames * width * height > 30e6 else 1
    pool = None
    if workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # the rendering processes start (imports) while this one builds the true world
        pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_worker_warm)
        for _ in range(workers):
            pool.submit(_noop)
    world_file = None
    stages: dict[str, list[float]] = {}
    try:
        # the true world first: the rendering processes need it, and they render while this process writes
        # the city models and simulates the GNSS
        world = build_true_world(spec, seed=seed, s_range=(0.0, min(spec.route.length, s_end + 80.0)))
        sun_az, sun_el = float(rng_drive.uniform(100, 250)), float(rng_drive.uniform(25, 55))
        t_frames = np.arange(frames) / rate_hz
        ref_t = np.union1d(t_frames, np.arange(0.0, duration + 1e-9, 0.1))
        reference = plan.trajectory(ref_t)
        body_frames = plan.trajectory(t_frames).poses
        (out / "images").mkdir(exist_ok=True)
        (out / "masks").mkdir(exist_ok=True)
        rows = [(float(t_frames[i]), f"images/{i:06d}.{ext}", f"masks/{i:06d}.png") for i in range(frames)]
        jobs = [(i, body_frames[i] @ T_body_cam) for i in range(frames)]
        rargs = dict(seed=seed, sun_azimuth_deg=sun_az, sun_elevation_deg=sun_el, image_ext=ext)
        t_world = time.perf_counter()
        if pool is not None:
            import pickle
            import tempfile

            # the world goes to the processes once, through a file that each loads with its first chunk
            with tempfile.NamedTemporaryFile("wb", prefix="fusionloc-world-", suffix=".pkl", delete=False) as f:
                pickle.dump((world.mesh, world.material, rargs, camera, str(out)), f, protocol=5)
                world_file = f.name
            # small interleaved chunks (2-3 frames): the processes finish within a frame of each other
            n_chunks = min(frames, workers * 40)
            futures = [pool.submit(_worker_frames, jobs[k::n_chunks], world_file) for k in range(n_chunks)]
    except BaseException:
        _abort(pool, world_file)
        raise

    try:  # what this process does while the frames render
        # city models
        (out / "models").mkdir(exist_ok=True)
        b2, b3 = lod2(spec), lod3(spec)
        write_citygml(out / "models" / "lod2.gml", b2, crs=spec.crs, origin=spec.origin)
        write_citygml(out / "models" / "lod3.gml", b3, crs=spec.crs, origin=spec.origin)
        if write_cityjson:
            _write_cityjson(out / "models" / "lod2.city.json", b2, crs=spec.crs, origin=spec.origin)
            _write_cityjson(out / "models" / "lod3.city.json", b3, crs=spec.crs, origin=spec.origin)
        if tile_size_m:
            from fusionloc.datasets.synthetic.tiles import write_tiles

            for lod, bs in ((2, b2), (3, b3)):
                write_tiles(out / "models" / "tiles" / f"lod{lod}", bs, crs=spec.crs, origin=spec.origin,
                            tile_size_m=tile_size_m)
                write_tiles(out / "models" / "tiles" / f"lod{lod}_json", bs, crs=spec.crs, origin=spec.origin,
                            tile_size_m=tile_size_m, fmt="cityjson", compress=True)
        t_models = time.perf_counter()

        # GNSS: the hidden sky through the LoD2 model
        gm = gnss_model or GnssErrorModel(rate_hz=gnss_rate_hz)
        tg = np.arange(0.0, duration + 1e-9, 1.0 / gm.rate_hz)
        ant = antenna_positions(plan.trajectory(tg).poses, lever)
        vc_model = VirtualCamera(buildings_to_mesh(b2))
        hidden = hidden_sky_fraction(vc_model, ant, gm.elevation_mask_deg)
        rng_gnss = np.random.default_rng(np.random.SeedSequence([seed, 3]))
        fixes, truth = simulate_gnss(tg, ant, hidden, gm, rng_gnss)
        with open(out / "gnss_truth.csv", "w") as f:
            f.write("t,err_x,err_y,err_z,outlier,valid,hidden_sky\n")
            for k in range(len(tg)):
                e = truth["error"][k]
                f.write(f"{tg[k]:.6f},{e[0]:.6f},{e[1]:.6f},{e[2]:.6f},{int(truth['outlier'][k])},"
                        f"{int(truth['valid'][k])},{hidden[k]:.4f}\n")
        t_gnss = time.perf_counter()
    except BaseException:
        _abort(pool, world_file)
        raise

    # the frames
    if pool is None:
        _worker_init(world.mesh, world.material, rargs, camera, str(out), 0)
        it = jobs
        if progress:
            from tqdm import tqdm

            it = tqdm(jobs, desc="simulate", unit="frame")
        for job in it:
            _worker_frame(job)
        _add_stages(stages, _worker_done())
    else:
        try:
            it = futures
            if progress:
                from concurrent.futures import as_completed

                from tqdm import tqdm

                it = tqdm(as_completed(futures), total=len(futures), desc="simulate", unit="chunk")
            for f in it:
                _add_stages(stages, f.result())
        finally:
            pool.shutdown(cancel_futures=True)
            Path(world_file).unlink(missing_ok=True)
    sun = _sun_vector(sun_az, sun_el)
    t_images = time.perf_counter()

    from fusionloc.datasets.tum import write_tum
    from fusionloc.types import Trajectory

    write_tum(out / "camera_reference.tum", Trajectory(t_frames, body_frames @ T_body_cam, name="camera"))
    models = {2: "models/lod2.gml", 3: "models/lod3.gml"}
    meta = {
        "generator": "fusionloc.datasets.synthetic", "preset": preset, "rate_hz": rate_hz, "mount": mount,
        "heading_deg": heading_deg,
        "gnss_model": gm.model_dump(mode="json"), "gnss_truth": "gnss_truth.csv",
        "camera_reference": "camera_reference.tum",
        "cityjson": {"2": "models/lod2.city.json", "3": "models/lod3.city.json"} if write_cityjson else {},
        "n_buildings": len(spec.buildings), "route_length_m": round(s_end - float(plan.s.min()), 3),
        "stops": [[round(a, 3), round(b, 3)] for a, b in plan.stops],
        "sun": np.round(sun, 6).tolist(),
        "true_world_triangles": int(world.mesh.n_triangles),
    }
    if tile_size_m:
        meta["tiles"] = {"size_m": tile_size_m, **{f"{lod}{kind}": f"models/tiles/lod{lod}{kind}"
                                                    for lod in (2, 3) for kind in ("", "_json")}}
    write_drive_tables(out, name=f"synthetic-{preset}-seed{seed}", crs=spec.crs, origin=spec.origin, camera=camera,
                       T_body_cam=T_body_cam, lever_arm=lever, frames=rows, gnss=fixes, reference=reference,
                       models=models, seed=seed, meta=meta)
    log.info("simulated %d frames (%s, seed %d) in %.1f s: world %.1f s, models %.1f s, gnss %.1f s, frames done "
             "%.1f s after the world", frames, preset, seed, time.perf_counter() - t_start, t_world - t_start,
             t_models - t_world, t_gnss - t_models, t_images - t_world)
    LAST_TIMING.clear()
    LAST_TIMING.update(world_s=t_world - t_start, models_s=t_models - t_world, gnss_s=t_gnss - t_models,
                       images_s=t_images - t_world, total_s=time.perf_counter() - t_start, workers=workers,
                       stages={k: (v[0], v[1]) for k, v in stages.items()})
    return out


# ------------------------------------------------------------------------------------ frame rendering
_W: dict = {}


def _sun_vector(az_deg: float, el_deg: float) -> np.ndarray:
    az, el = np.deg2rad(az_deg), np.deg2rad(el_deg)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def _n_cpus() -> int:
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _png_params(mask: bool = False) -> list[int]:
    """Fast lossless PNG: zlib level 1 and one filter for every row (libpng's adaptive choice among the five
    filters costs as much as the compression): Sub and Huffman coding only for the noisy photos (~5 % larger
    than the adaptive filters, half the time), Up and run lengths for the flat masks."""
    import cv2

    p = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY,
         cv2.IMWRITE_PNG_STRATEGY_RLE if mask else cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
    if hasattr(cv2, "IMWRITE_PNG_FILTER"):  # OpenCV >= 4.11
        p += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP if mask else cv2.IMWRITE_PNG_FILTER_SUB]
    elif not mask:
        p[3] = cv2.IMWRITE_PNG_STRATEGY_RLE  # with the adaptive filters RLE is faster and smaller
    return p


def _keep_freed_memory() -> None:
    """glibc: serve the frame-sized temporaries (up to 32 MB) from the heap and keep freed memory, instead of
    fresh zeroed pages from the kernel for each (a fifth of a frame's time went to page faults)."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc
        return
    libc.mallopt(-3, 32 << 20)  # M_MMAP_THRESHOLD
    libc.mallopt(-1, 1 << 30)  # M_TRIM_THRESHOLD


def _noop() -> None:
    pass


def _abort(pool, world_file) -> None:
    if pool is not None:
        pool.shutdown(wait=False, cancel_futures=True)
    if world_file is not None:
        Path(world_file).unlink(missing_ok=True)


def _worker_warm() -> None:
    """Initializer of a rendering process: the heavy imports, one thread for OpenCV, glibc keeps freed memory."""
    import importlib

    import cv2

    importlib.import_module("fusionloc.datasets.synthetic.images")  # open3d and the renderer
    cv2.setNumThreads(1)
    _keep_freed_memory()


def _worker_init(mesh, material, rargs, camera, out, nthreads=0):
    from concurrent.futures import ThreadPoolExecutor

    import cv2

    from fusionloc.datasets.synthetic.images import PhotoRenderer

    rargs = dict(rargs)
    ext = rargs.pop("image_ext", "png")
    png = _png_params()
    _W.update(renderer=PhotoRenderer(mesh, material, nthreads=nthreads, **rargs), camera=camera, out=Path(out),
              seed=rargs["seed"], png=_png_params(mask=True), ext=ext,
              img_params=png if ext == "png" else [cv2.IMWRITE_JPEG_QUALITY, 92],
              # in-process rendering encodes in a thread (OpenCV releases the GIL) while the next frame renders
              writer=ThreadPoolExecutor(1) if nthreads != 1 else None, pending=[], encode=[0.0, 0.0])


def _encode(path: str, rgb: np.ndarray, params) -> tuple[float, float]:
    """Write an RGB image; returns (wall, CPU seconds) of this thread."""
    import cv2

    t0, c0 = time.perf_counter(), time.thread_time()
    if not cv2.imwrite(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params):
        from fusionloc.errors import FusionlocError

        raise FusionlocError(f"simulate: cannot write {path}")
    return time.perf_counter() - t0, time.thread_time() - c0


def _worker_flush() -> None:
    for f in _W.get("pending", []):
        w, c = f.result()
        _W["encode"][0] += w
        _W["encode"][1] += c
    _W["pending"] = []


def _worker_frame(job) -> None:
    i, T_world_cam = job
    img, mask, _ = _W["renderer"].render(_W["camera"], T_world_cam,
                                         np.random.default_rng(np.random.SeedSequence([_W["seed"], 2, i])))
    if len(_W["pending"]) > 4:
        _worker_flush()
    for path, arr, params in ((_W["out"] / "images" / f"{i:06d}.{_W['ext']}", img, _W["img_params"]),
                              (_W["out"] / "masks" / f"{i:06d}.png", mask, _W["png"])):
        if _W["writer"] is None:
            w, c = _encode(str(path), arr, params)
            _W["encode"][0] += w
            _W["encode"][1] += c
        else:
            _W["pending"].append(_W["writer"].submit(_encode, str(path), arr, params))


def _worker_stages() -> dict[str, list[float]]:
    """The stage seconds (wall, CPU) since the last call, encoding included."""
    _worker_flush()
    st = _W["renderer"].stage_s
    st["encode"] = _W["encode"]
    st["frames"] = [float(_W["renderer"].frames_rendered)] * 2
    _W["renderer"].stage_s, _W["encode"] = {}, [0.0, 0.0]
    _W["renderer"].frames_rendered = 0
    return st


def _worker_done() -> dict[str, list[float]]:
    st = _worker_stages()
    if _W["writer"] is not None:
        _W["writer"].shutdown()
    _W.clear()
    return st


def _worker_frames(jobs, world_file: str) -> dict[str, list[float]]:
    if _W.get("world_file") != world_file:  # the first chunk of this process: load the world
        import pickle

        with open(world_file, "rb") as f:
            mesh, material, rargs, camera, out = pickle.load(f)
        _W.clear()
        # one ray-caster thread per process: the processes already fill the cores
        _worker_init(mesh, material, rargs, camera, out, nthreads=1)
        _W["world_file"] = world_file
    for job in jobs:
        _worker_frame(job)
    return _worker_stages()


def _add_stages(acc: dict, st: dict) -> None:
    for k, (w, c) in st.items():
        a = acc.setdefault(k, [0.0, 0.0])
        a[0] += w
        a[1] += c

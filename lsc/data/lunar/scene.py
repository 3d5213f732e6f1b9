"""Scene parameters, the Scene record and ``generate_scene``.

One seed fixes a whole scene. ``np.random.default_rng(seed)`` is spawned into four
independent streams -- illumination/camera parameters, object layout, terrain texture,
sensor noise -- so fixing one parameter (say the sun elevation) leaves the layout, the
terrain and the noise of that seed unchanged, and the layout and large-scale terrain are
the same at every render size. No global RNG state is read or written.

Pipeline (all on the ground plane until the camera step):
heightfield + albedo (terrain.py) -> craters, then rocks (objects.py), painting an
instance-id map in occlusion order (craters oldest first, a younger one over an older
one; rocks over craters; rocks sorted far to near so nearer rocks occlude farther ones)
-> cast shadows + shading (render.py) -> optional perspective warp with a black sky band
-> vignetting -> auto-exposure x exposure factor -> shot + read noise -> 12-bit ADC ->
gamma -> uint8 RGB. Instances whose visible part has fewer than ``min_pixels`` pixels are
dropped from the labels.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from lsc.data.lunar import objects, render, terrain
from lsc.errors import LscInputError

Range = float | tuple[float, float]

KINDS = ("lunar", "black", "flat")
CLASS_NAMES = ("rock", "crater")
ROCK, CRATER = 0, 1
_N_UNIFORMS = 24  # fixed draw count of the parameter stream (keeps streams aligned)
SHADOW_CELLS = 320  # default shadow sweep resolution (short side, pixels)


@dataclass(frozen=True)
class SceneParams:
    """Distributions of the scene parameters; a scalar fixes a value, a (lo, hi) pair samples.

    Ranges marked log are sampled log-uniformly, the others uniformly; counts are integers
    uniform on [lo, hi]. Radii are fractions of min(H, W).
    """

    kind: str = "lunar"                       # 'lunar' | 'black' (all zero) | 'flat' (uniform grey)
    sun_elevation_deg: Range = (3.0, 40.0)
    sun_azimuth_deg: Range = (0.0, 360.0)
    exposure: Range = (0.2, 2.2)              # log; x auto-exposure (1 = nominal)
    noise_sigma: Range = (0.001, 0.02)        # log; read noise, fraction of full scale
    shot_noise: Range = (2e-4, 2e-3)          # log; shot variance per unit signal (1/full well)
    n_rocks: tuple[int, int] | int = (4, 30)
    n_craters: tuple[int, int] | int = (1, 8)
    rock_radius: tuple[float, float] = (0.012, 0.08)
    crater_radius: tuple[float, float] = (0.03, 0.25)
    roughness: Range = (0.6, 1.4)
    albedo: Range = (0.10, 0.16)
    ambient: Range = (0.003, 0.03)            # log; shadow fill light / sunlit flat ground
    lunar_lambert_l: Range = (0.5, 0.9)
    ground_specular: Range = (0.0, 0.08)
    perspective: float = 0.6                  # probability of a forward-tilted camera
    sky: float = 0.5                          # probability of a black sky band (if perspective)
    vignetting: Range = (0.0, 0.4)
    shadow_scale: float | None = None         # shadow sweep resolution; None: min(1, 320 / min(H, W))
    min_pixels: int = 24
    flat_level: float = 0.5                   # display value of 'flat' frames
    flat_noise: float = 0.002                 # read noise of 'flat' frames

    def __post_init__(self):
        if self.kind not in KINDS:
            raise LscInputError(f"SceneParams.kind must be one of {KINDS}, got {self.kind!r}")
        checks = {
            "sun_elevation_deg": (0.0, 89.0), "sun_azimuth_deg": (-360.0, 720.0),
            "exposure": (1e-6, 1e3), "noise_sigma": (0.0, 1.0), "shot_noise": (0.0, 1.0),
            "roughness": (0.0, 10.0), "albedo": (1e-3, 1.0), "ambient": (0.0, 1.0),
            "lunar_lambert_l": (0.0, 1.0), "ground_specular": (0.0, 2.0),
            "vignetting": (0.0, 0.95), "rock_radius": (1e-4, 1.0), "crater_radius": (1e-4, 1.0),
            "n_rocks": (0, 10000), "n_craters": (0, 10000),
        }
        for name, (lo, hi) in checks.items():
            v = getattr(self, name)
            pair = v if isinstance(v, tuple) else (v, v)
            if len(pair) != 2 or not all(isinstance(p, (int, float)) for p in pair):
                raise LscInputError(f"SceneParams.{name} must be a number or a (lo, hi) pair, got {v!r}")
            if not (lo <= pair[0] <= pair[1] <= hi):
                raise LscInputError(f"SceneParams.{name}={v!r} must satisfy {lo} <= lo <= hi <= {hi}")
        for name in ("perspective", "sky"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise LscInputError(f"SceneParams.{name} is a probability, got {getattr(self, name)!r}")
        if self.shadow_scale is not None and not 0.05 <= self.shadow_scale <= 1.0:
            raise LscInputError(f"SceneParams.shadow_scale must be in [0.05, 1], got {self.shadow_scale!r}")
        if self.min_pixels < 1:
            raise LscInputError(f"SceneParams.min_pixels must be >= 1, got {self.min_pixels!r}")
        if not 0.0 <= self.flat_level <= 1.0:
            raise LscInputError(f"SceneParams.flat_level must be in [0, 1], got {self.flat_level!r}")

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    def replace(self, **changes) -> "SceneParams":
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d.update(changes)
        return SceneParams(**d)


@dataclass
class Scene:
    """One rendered frame and its instance labels.

    ``masks[k]`` is the visible part of instance k (bool, H x W); ``classes[k]`` is 0 rock or
    1 crater; ``boxes[k]`` = (x1, y1, x2, y2) pixel-edge coordinates of the mask's extent
    (x2 = last column + 1), float32; ``meta`` holds the sampled parameters (JSON-ready).
    """

    image: np.ndarray
    masks: np.ndarray
    classes: np.ndarray
    boxes: np.ndarray
    meta: dict = field(default_factory=dict)


def _pick(spec: Range, u: float, log: bool = False) -> float:
    if not isinstance(spec, tuple):
        return float(spec)
    lo, hi = spec
    if log and lo > 0:
        return float(math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo))))
    return float(lo + u * (hi - lo))


def _pick_int(spec, u: float) -> int:
    if not isinstance(spec, tuple):
        return int(spec)
    lo, hi = int(spec[0]), int(spec[1])
    return min(hi, lo + int(u * (hi - lo + 1)))


def check_size(size) -> tuple[int, int]:
    try:
        h, w = (int(size[0]), int(size[1]))
    except (TypeError, ValueError, IndexError):
        raise LscInputError(f"size must be (H, W), got {size!r}") from None
    if len(size) != 2 or h < 16 or w < 16 or h > 8192 or w > 8192:
        raise LscInputError(f"size must be (H, W) with 16 <= H, W <= 8192, got {tuple(size)!r}")
    return h, w


def check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise LscInputError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def _sample_meta(p: SceneParams, u: np.ndarray, seed: int, size) -> dict:
    persp = bool(u[11] < p.perspective)
    sky = bool(persp and u[12] < p.sky)
    return {
        "seed": seed, "size": [size[0], size[1]], "kind": p.kind,
        "sun_elevation_deg": _pick(p.sun_elevation_deg, u[0]),
        "sun_azimuth_deg": _pick(p.sun_azimuth_deg, u[1]) % 360.0,
        "exposure": _pick(p.exposure, u[2], log=True),
        "noise_sigma": _pick(p.noise_sigma, u[3], log=True),
        "shot_noise": _pick(p.shot_noise, u[4], log=True),
        "n_rocks": _pick_int(p.n_rocks, u[5]),
        "n_craters": _pick_int(p.n_craters, u[6]),
        "roughness": _pick(p.roughness, u[7]),
        "albedo": _pick(p.albedo, u[8]),
        "ambient": _pick(p.ambient, u[9], log=True),
        "lunar_lambert_l": _pick(p.lunar_lambert_l, u[10]),
        "perspective": persp,
        "horizon": (0.06 + 0.22 * float(u[13])) if sky else 0.0,
        "near_width": (0.45 + 0.35 * float(u[14])) if persp else 1.0,
        "camera_elevation_deg": (15.0 + 30.0 * float(u[15])) if persp else 90.0,
        "vignetting": _pick(p.vignetting, u[16]),
        "ground_specular": _pick(p.ground_specular, u[17]),
        "tint": [1.0, round(0.965 + 0.03 * float(u[18]), 4), round(0.92 + 0.06 * float(u[19]), 4)],
    }


def _degenerate(p: SceneParams, meta: dict, h: int, w: int, noise_rng) -> np.ndarray:
    if p.kind == "black":
        return np.zeros((h, w, 3), dtype=np.uint8)
    level = np.full((h, w), render.linear_for_display(p.flat_level), dtype=np.float32)
    meta["noise_sigma"], meta["shot_noise"] = p.flat_noise, 0.0
    return render.expose(level, 1.0, (1.0, 1.0, 1.0), p.flat_noise, 0.0, noise_rng)


def _ground(r_tex, h: int, w: int, meta: dict):
    """Terrain heightfield (pixels), albedo and the rock bump field on the ground plane."""
    height = terrain.base_heightfield(r_tex, (h, w), meta["roughness"])
    albedo = terrain.albedo_field(r_tex, (h, w), meta["albedo"], contrast=0.12)
    bump = terrain.pyramid_noise(r_tex, (h, w), base=24, levels=3, persistence=0.6)
    grain = terrain.grain_noise(r_tex, (h, w), cells=max(1.0, min(h, w) / 420.0))  # drawn last
    height += grain * np.float32(0.00025 * min(h, w))
    albedo *= 1.0 + np.float32(0.08) * grain
    return height, albedo, bump


def _place_objects(r_lay, p: SceneParams, meta: dict, height, albedo, bump, labels: bool):
    """Stamp craters then rocks; returns (specular map, id map or None, windows).

    ``windows[k - 1] = (class, y0, y1, x0, x1)`` is the ground patch of instance id k.
    """
    h, w = height.shape
    craters = objects.sample_craters(r_lay, meta["n_craters"], p.crater_radius)
    rocks = objects.sample_rocks(r_lay, meta["n_rocks"], p.rock_radius)
    rocks.sort(key=lambda r: r.cy + r.radius * min(h, w) / h)  # far (top) to near (bottom)
    axes = terrain.pixel_axes(h, w)
    ids = np.zeros((h, w), dtype=np.uint16) if labels else None
    windows: list[tuple[int, int, int, int, int]] = []

    def paint(cls, st):
        if st is not None and labels:
            y0, y1, x0, x1, m = st
            windows.append((cls, y0, y1, x0, x1))
            ids[y0:y1, x0:x1][m] = len(windows)

    for cr in craters:
        paint(CRATER, objects.stamp_crater(cr, height, albedo, axes))
    rock_h = np.zeros((h, w), dtype=np.float32)
    spec = np.full((h, w), np.float32(meta["ground_specular"]), dtype=np.float32)
    for rk in rocks:
        paint(ROCK, objects.stamp_rock(rk, rock_h, albedo, spec, bump, axes))
    height += rock_h
    return spec, ids, windows


def _light(p: SceneParams, meta: dict, height, albedo, spec):
    """Cast shadows and shade: linear ground-plane radiance."""
    h, w = height.shape
    sun = render.sun_vector(meta["sun_elevation_deg"], meta["sun_azimuth_deg"])
    view = render.view_vector(meta["camera_elevation_deg"])
    lit = render.cast_shadow(height, meta["sun_elevation_deg"], meta["sun_azimuth_deg"],
                             scale=p.shadow_scale or min(1.0, SHADOW_CELLS / min(h, w)))
    lp = meta["lunar_lambert_l"]
    flat = float(render.lunar_lambert(np.float32(sun[2]), np.float32(view[2]), lp))
    return render.shade(height, albedo, spec, lit, sun, view, lp, meta["ambient"] * flat)


def _camera(meta: dict, rad, ids):
    """Perspective warp + sky band (optional) and vignetting; returns (rad, ids, hmat)."""
    h, w = rad.shape
    hmat = None
    meta["horizon_row"] = 0
    if meta["perspective"]:
        hmat = render.perspective_matrix((h, w), meta["horizon"], meta["near_width"])
        meta["horizon_row"] = int(math.ceil(meta["horizon"] * h))
        rad = render.warp_to_image(rad, hmat, meta["horizon_row"], nearest=False)
        if ids is not None:
            ids = render.warp_to_image(ids, hmat, meta["horizon_row"], nearest=True)
    render.vignette(rad, meta["vignetting"])
    return rad, ids, hmat


def _render(seed: int, size, params: SceneParams | None, labels: bool):
    p = params if params is not None else SceneParams()
    if not isinstance(p, SceneParams):
        raise LscInputError(f"params must be a SceneParams, got {type(p).__name__}")
    seed = check_seed(seed)
    h, w = check_size(size)
    r_par, r_lay, r_tex, r_noise = np.random.default_rng(seed).spawn(4)
    meta = _sample_meta(p, r_par.random(_N_UNIFORMS), seed, (h, w))
    if p.kind != "lunar":
        meta.update(n_rocks=0, n_craters=0, n_instances=0)
        return _degenerate(p, meta, h, w, r_noise), None, meta
    height, albedo, bump = _ground(r_tex, h, w, meta)
    spec, ids, windows = _place_objects(r_lay, p, meta, height, albedo, bump, labels)
    rad = _light(p, meta, height, albedo, spec)
    rad, ids, hmat = _camera(meta, rad, ids)
    meta["gain"] = meta["exposure"] * render.auto_exposure_gain(rad, meta["horizon_row"])
    image = render.expose(rad, meta["gain"], tuple(meta["tint"]), meta["noise_sigma"],
                          meta["shot_noise"], r_noise)
    return image, ((ids, windows, hmat) if labels else None), meta


def _extract(ids: np.ndarray, windows, hmat, min_pixels: int, h: int, w: int):
    keep_masks, classes, boxes = [], [], []
    for k, (cls, y0, y1, x0, x1) in enumerate(windows, start=1):
        if hmat is not None:
            # the ground patch grown by a pixel, projected: bounds its nearest-neighbour image
            corners = np.array([[x0 - 1, y0 - 1], [x1 + 1, y0 - 1], [x1 + 1, y1 + 1], [x0 - 1, y1 + 1]],
                               dtype=np.float64)
            pts = render.ground_to_image_points(hmat, corners)
            x0, y0 = max(0, int(np.floor(pts[:, 0].min())) - 2), max(0, int(np.floor(pts[:, 1].min())) - 2)
            x1, y1 = min(w, int(np.ceil(pts[:, 0].max())) + 2), min(h, int(np.ceil(pts[:, 1].max())) + 2)
            if x0 >= x1 or y0 >= y1:
                continue
        sub = ids[y0:y1, x0:x1] == k
        if int(np.count_nonzero(sub)) < min_pixels:
            continue
        rows = np.flatnonzero(sub.any(axis=1))
        cols = np.flatnonzero(sub.any(axis=0))
        boxes.append((x0 + cols[0], y0 + rows[0], x0 + cols[-1] + 1, y0 + rows[-1] + 1))
        classes.append(cls)
        keep_masks.append((sub, y0, y1, x0, x1))
    masks = np.zeros((len(keep_masks), h, w), dtype=bool)
    for i, (sub, y0, y1, x0, x1) in enumerate(keep_masks):
        masks[i, y0:y1, x0:x1] = sub
    return (masks, np.asarray(classes, dtype=np.int64),
            np.asarray(boxes, dtype=np.float32).reshape(-1, 4))


def generate_scene(seed: int, size: tuple[int, int] = (640, 640),
                   params: SceneParams | None = None) -> Scene:
    """Render the lunar scene of ``seed`` at ``size`` = (H, W) with its instance labels.

    Deterministic: the same (seed, size, params) gives byte-identical image and masks.

    >>> s = generate_scene(7, (320, 320))
    >>> s.image.shape, s.image.dtype, s.masks.shape[1:]
    ((320, 320, 3), dtype('uint8'), (320, 320))
    """
    image, lab, meta = _render(seed, size, params, labels=True)
    h, w = image.shape[:2]
    p = params if params is not None else SceneParams()
    if lab is None:
        return Scene(image, np.zeros((0, h, w), dtype=bool), np.zeros(0, dtype=np.int64),
                     np.zeros((0, 4), dtype=np.float32), meta)
    masks, classes, boxes = _extract(*lab, p.min_pixels, h, w)
    meta["n_instances"] = int(len(classes))
    return Scene(image, masks, classes, boxes, meta)


def render_image(seed: int, size: tuple[int, int] = (640, 640),
                 params: SceneParams | None = None) -> np.ndarray:
    """The image of ``generate_scene(seed, size, params)`` without building labels (faster)."""
    return _render(seed, size, params, labels=False)[0]

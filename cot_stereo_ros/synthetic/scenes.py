"""Procedural driving-like stereo scenes with exact ground truth.

A street world (road with markings and car shadows, curbs, sidewalks, verges, buildings, cars,
poles with signs, trees, fences, wires, clutter, floating panels, far hills, sky) built of planar
surfaces and rendered by ``synthetic.render``: disparity of both views and the occlusion mask are
exact; the two cameras differ in exposure, gain, vignetting, blur, gamma and noise. Everything is
deterministic by seed; every setting is in ``config/synthetic.yaml``.

Public API: ``render_pair(seed, cfg=None, domain=None) -> StereoSample``,
``render_drive(n_frames, seed, cfg=None, domain=None) -> Iterator[StereoSample]`` (smooth
ego-motion through one world, moving cars), ``synthetic_config(cfg, domain)`` (the effective
settings) and ``render_surfaces`` (render a given list of ``Surface``, for tests). The domain
(``default`` or ``shifted``: other light, sky, textures and cameras) is chosen by the ``domain``
argument or the config key ``domain``; presets live in ``config/synthetic.yaml`` under ``domains``.
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import logging
import math
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from cot_stereo_ros.config import ConfigError, load_config, merge, parse_overrides
from cot_stereo_ros.metrics import truth_valid
from cot_stereo_ros.synthetic.render import CameraResponse, Surface, World, expose, render_surfaces, render_views, rotation_cw
from cot_stereo_ros.synthetic.textures import TextureBank, texture_bank
from cot_stereo_ros.geometry import StereoRig

__all__ = ["StereoSample", "Surface", "World", "render_pair", "render_drive", "render_surfaces",
           "synthetic_config", "make_rig", "build_world", "build_objects_world"]


# --------------------------------------------------------------------------------------------
# Data types
# --------------------------------------------------------------------------------------------
@dataclasses.dataclass
class StereoSample:
    """One rendered rectified pair and its exact ground truth.

    ``left``/``right``: HxWx3 uint8 RGB. ``disp_left``/``disp_right``: float32 HxW pixels,
    ``x_right = x_left - d`` (``disp_right`` is indexed by right pixels: ``x_left = x_right + d``);
    sky is at infinity (0). ``occ_left``: bool HxW, left pixels with no visible match in the right
    image (hidden or out of view). ``rig``: ``geometry.StereoRig`` (``f, baseline, cx, cy, width,
    height``). ``pose``: 4x4 camera-to-world transform of the left camera (x right, y down,
    z forward; the world is the first frame's camera), for drives and checks.
    """

    left: np.ndarray
    right: np.ndarray
    disp_left: np.ndarray
    disp_right: np.ndarray
    occ_left: np.ndarray
    rig: StereoRig
    seed: int = 0
    frame: int = 0
    domain: str = "default"
    pose: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))

    @property
    def valid(self) -> np.ndarray:
        """Where ground truth exists: :func:`truth_valid` of ``disp_left``."""
        return truth_valid(self.disp_left)


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=1)
def _defaults() -> dict[str, Any]:
    return load_config("synthetic.yaml")


def synthetic_config(cfg: Mapping[str, Any] | None = None, domain: str | None = None) -> dict[str, Any]:
    """Effective generator settings: shipped defaults, ``cfg`` overrides, then the domain preset.

    Unknown keys raise ``ConfigError`` (a typo guard). ``domain`` (or ``cfg["domain"]``) picks an
    entry of ``domains`` whose values are merged over the rest.
    """
    base = copy.deepcopy(_defaults())
    if cfg:
        base = merge(base, cfg)
    name = domain if domain is not None else base.get("domain", "default")
    domains = base.pop("domains")
    if name not in domains:
        raise ConfigError(f"unknown synthetic domain {name!r} (known: {', '.join(sorted(domains))})")
    out = merge(base, domains[name] or {})
    out["domain"] = name
    _check_values(out, _defaults())
    dirs = out.get("photo_dirs") or []
    if not isinstance(dirs, list) or not all(isinstance(d, str) for d in dirs):
        raise ConfigError(f"synthetic setting photo_dirs must be a list of folders, got {dirs!r}")
    return out


def scene_bank(cfg: Mapping[str, Any]) -> TextureBank:
    """The texture bank of effective settings ``cfg`` (tile size and photo folders; built once)."""
    return texture_bank(int(cfg["texture_size"]), cfg.get("photo_dirs") or ())


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_values(cfg: Mapping[str, Any], defaults: Mapping[str, Any], path: str = "") -> None:
    """Where a default is a number or a list of numbers, the setting must be one too; a two-element
    range must read [lo, hi] with lo <= hi; a ``*_prob`` must lie in [0, 1]. ``ConfigError`` names the key."""
    for key, default in defaults.items():
        if key == "domains" or key not in cfg:
            continue
        value, name = cfg[key], f"{path}{key}"
        if isinstance(default, Mapping) and isinstance(value, Mapping):
            _check_values(value, default, name + ".")
            continue
        numeric = _is_number(default) or (isinstance(default, list) and default and all(map(_is_number, default)))
        if not numeric:
            continue
        items = value if isinstance(value, list) else [value]
        if not items or not all(map(_is_number, items)):
            raise ConfigError(f"synthetic setting {name} must be a number or a list of numbers, got {value!r}")
        if isinstance(value, list) and len(value) == 2 and value[0] > value[1]:
            raise ConfigError(f"synthetic setting {name} is a range [lo, hi] with lo <= hi, got {value!r}")
        if key.endswith("_prob") and not all(0.0 <= v <= 1.0 for v in items):
            raise ConfigError(f"synthetic setting {name} is a probability in [0, 1], got {value!r}")


def make_rig(cfg: Mapping[str, Any]) -> StereoRig:
    """The rendering rig: ``cfg['rig']`` scaled by ``cfg['render_scale']`` (baseline unchanged)."""
    r, s = cfg["rig"], float(cfg.get("render_scale", 1.0))
    W, H, f, B = int(r["width"]), int(r["height"]), float(r["f"]), float(r["baseline"])
    if not (W > 0 and H > 0 and f > 0 and B > 0 and s > 0):
        raise ConfigError(f"synthetic rig needs width, height, f, baseline and render_scale > 0, got {dict(r)}, scale {s}")
    cx = (W - 1) / 2.0 if r.get("cx") is None else float(r["cx"])
    cy = (H - 1) / 2.0 if r.get("cy") is None else float(r["cy"])
    w, h = max(8, round(W * s)), max(8, round(H * s))
    sx, sy = w / W, h / H
    return StereoRig.synthetic(f * sx, B, w, h, cx=(cx + 0.5) * sx - 0.5, cy=(cy + 0.5) * sy - 0.5)


def _uni(rng: np.random.Generator, r: Any) -> float:
    if isinstance(r, (list, tuple)):
        return float(rng.uniform(r[0], r[1]))
    return float(r)


def _loguni(rng: np.random.Generator, lo: float, hi: float) -> float:
    """Log-uniform in [lo, hi]: depth spread evenly over disparity octaves."""
    return float(math.exp(rng.uniform(math.log(lo), math.log(max(hi, lo * 1.0001)))))


def _int(rng: np.random.Generator, r: Any) -> int:
    if isinstance(r, (list, tuple)):
        return int(rng.integers(int(r[0]), int(r[1]) + 1))
    return int(r)


# --------------------------------------------------------------------------------------------
# World generation
# --------------------------------------------------------------------------------------------
def _unit(v: Sequence[float]) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


class _Builder:
    """Draws materials and appends surfaces; one per scene."""

    def __init__(self, rng: np.random.Generator, cfg: Mapping[str, Any], bank: TextureBank) -> None:
        self.rng, self.cfg, self.bank = rng, cfg, bank
        app = cfg["appearance"]
        self.app = app
        el = math.radians(_uni(rng, app["sun_elevation_deg"]))
        az = math.radians(_uni(rng, app["sun_azimuth_deg"]))
        # direction towards the sun (Y is down): up component -sin(el)
        self.sun = np.array([math.cos(el) * math.sin(az), -math.sin(el), math.cos(el) * math.cos(az)])
        self.ambient = _uni(rng, app["ambient"])
        self.sun_int = _uni(rng, app["sun_intensity"])
        self.light = np.asarray(app["light_tint"], np.float64)
        self.surfaces: list[Surface] = []

    def material(self, cls: str) -> dict[str, Any]:
        rng, app = self.rng, self.app
        photo_ok = cls in ("building", "clutter", "sign", "floating")
        if photo_ok and rng.random() < float(app["photo_prob"]):
            names = self.bank.matching("photo")
        else:
            pats = app["textures"].get(cls if cls != "floating" else "clutter") or ["proc:flat"]
            names = []
            pat = pats[int(rng.integers(len(pats)))]
            names = self.bank.matching(pat)
        if not names:
            names = self.bank.matching("proc:noise")
        name = names[int(rng.integers(len(names)))]
        scale = float(app.get("density_scale", {}).get(cls, 1.0))
        tint = np.clip(1.0 + rng.normal(0.0, float(app["tint_std"]), 3), 0.5, 1.5)
        mat = dict(  # the draws in this order: scenes rendered before a key was added stay as they were
            texture=name,
            density=_uni(rng, app["texture_density"]) * scale,
            rotation=float(rng.choice([0.0, 0.0, math.pi / 2, rng.uniform(-0.3, 0.3)])
                           ) if cls in ("clutter", "floating", "sign") else 0.0,
            offset=(float(rng.uniform(0, 4096)), float(rng.uniform(0, 4096))),
            colour=(tint * _uni(rng, app["brightness"])).astype(np.float32),
            saturation=_uni(rng, app["saturation"]),
        )
        gloss = (app.get("gloss") or {}).get(cls)
        if gloss:  # from a generator seeded by the texture offset: the scene's other draws do not move
            mat["gloss"] = _uni(np.random.default_rng(int(mat["offset"][0] * 1e6)), gloss)
        return mat

    def shade(self, normal: np.ndarray) -> np.ndarray:
        lam = max(0.0, float(np.dot(normal, self.sun)))
        return (self.ambient + self.sun_int * lam) * self.light

    def add(self, origin, u_axis, v_axis, size, normal, cls: str, mat: dict | None = None, **kw) -> Surface:
        mat = dict(mat or self.material(cls))
        normal = _unit(normal)
        mat["colour"] = (np.asarray(mat["colour"]) * self.shade(normal)).astype(np.float32)
        s = Surface(np.asarray(origin, np.float64), _unit(u_axis), _unit(v_axis), (float(size[0]), float(size[1])),
                    normal, **mat, **kw)
        self.surfaces.append(s)
        return s

    def quad_facing(self, centre, width, height, yaw, cls: str, mat=None, **kw) -> Surface:
        """An upright rectangle centred at ``centre`` (x, y of its middle, z), facing the camera (-z) turned by yaw."""
        R = _rot_y(yaw)
        U, V = R @ np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
        origin = np.asarray(centre, np.float64) - U * width / 2 - V * height / 2
        return self.add(origin, U, V, (width, height), R @ np.array([0, 0, -1.0]), cls, mat, **kw)

    def box(self, bottom_centre, size, yaw: float, cls: str, mat=None, velocity=None, top=True) -> None:
        """A yawed box standing on ``bottom_centre`` (x, y of its bottom, z): size (w, h, l)."""
        w, h, l = size
        R = _rot_y(yaw)
        ex, ey, ez = R[:, 0], R[:, 1], R[:, 2]
        c = np.asarray(bottom_centre, np.float64)
        mat = mat or self.material(cls)
        vel = np.zeros(3) if velocity is None else np.asarray(velocity, np.float64)
        corner = c - ex * w / 2 - ey * h - ez * l / 2  # top-left-back corner (y is down)
        faces = [
            (corner, ex, ey, (w, h), -ez),  # back (towards the camera when yaw = 0)
            (corner + ez * l, ex, ey, (w, h), ez),  # front
            (corner, ez, ey, (l, h), -ex),  # left side
            (corner + ex * w, ez, ey, (l, h), ex),  # right side
        ]
        if top:
            faces.append((corner, ex, ez, (w, l), -ey))
        for o, U, V, sz, n in faces:
            self.add(o, U, V, sz, n, cls, mat, velocity=vel, closed=True)


def build_world(rng: np.random.Generator, cfg: Mapping[str, Any], rig: StereoRig, length: float = 0.0,
                bank: TextureBank | None = None) -> tuple[World, float]:
    """A street scene (surfaces in world coordinates; the left camera starts at the origin looking
    along +z, x right, y down) and the camera height. ``length``: extra road for a drive."""
    bank = bank or scene_bank(cfg)
    sc, cam, sh = cfg["scene"], cfg["camera"], cfg["shapes"]
    b = _Builder(rng, cfg, bank)
    h = _uni(rng, cam["height"])
    f_full = float(cfg["rig"]["f"])
    z_min = f_full * float(cfg["rig"]["baseline"]) / float(cfg["max_disparity"]) * 1.15  # margin
    far = float(sc["far"]) + length
    D = _uni(rng, sc["backdrop_distance"]) + length
    rh = _uni(rng, sc["road_half_width"])
    sw = _uni(rng, sc["sidewalk_width"])
    curb = _uni(rng, sc["curb_height"])
    z0 = -float(sh["behind_camera"])  # the world starts behind the camera (drives, wide field of view near the car)
    ground_y, walk_y = h, h - curb
    wide = 1.6 * D
    up = np.array([0, -1.0, 0])
    X, Y, Z = np.eye(3)

    # road with lane markings, curbs, sidewalks, verge
    lane_w = _uni(rng, sh["lane_width"])
    n_lanes = max(1, int(2 * rh // lane_w))
    lanes = tuple(float(rh - n_lanes * lane_w / 2 + i * lane_w) for i in range(1, n_lanes))
    marked = rng.random() < float(sc["lane_markings_prob"])
    road_params = {"rh": rh, "lanes": lanes if marked else (), "edges": marked, "period": _uni(rng, sh["marking_period"]),
                   "duty": _uni(rng, sh["marking_duty"]), "shadows": [], "u0": -rh, "v0": z0}
    b.add([-rh, ground_y, z0], X, Z, (2 * rh, D - z0), up, "road", decal="road", decal_params=road_params)
    horiz = math.hypot(b.sun[0], b.sun[2])
    sun_tan = max(-b.sun[1] / max(horiz, 1e-6), 0.15)
    sun_dir = -np.array([b.sun[0], b.sun[2]]) / max(horiz, 1e-6)  # shadows fall away from the sun
    shadow_k = 1.0 - b.ambient / (b.ambient + b.sun_int * max(0.0, -b.sun[1]))
    curb_mat = b.material("sidewalk")
    for s in (-1.0, 1.0):
        b.add([s * rh, walk_y, z0], Z, Y, (far - z0, curb), [-s, 0, 0], "sidewalk", curb_mat)
        x_in = rh if s > 0 else -rh - sw
        b.add([x_in, walk_y, z0], X, Z, (sw, far - z0), up, "sidewalk")
        x_v = rh + sw if s > 0 else -wide
        b.add([x_v, walk_y, z0], X, Z, (wide - rh - sw, D - z0), up, "verge")

    # buildings along both sides (boxes: street faces are slanted planes, ends fronto-parallel)
    for s in (-1.0, 1.0):
        z = z0
        while z < far:
            L = _uni(rng, sc["building_length"])
            if rng.random() < float(sc["building_gap_prob"]):
                z += L * 0.6
                continue
            depth = _uni(rng, sc["building_depth"])
            xf = s * (rh + sw + _uni(rng, sc["building_setback"]))
            b.box([xf + s * depth / 2, walk_y, z + L / 2], (depth, _uni(rng, sc["building_height"]), L), 0.0,
                  "building", top=False)
            z += L + _uni(rng, sh["building_spacing"])
    for _ in range(_int(rng, sc["cross_buildings"])):
        cb = sh["cross_building"]
        zc = _uni(rng, [float(cb["near"]) * far, far])
        wdt = _uni(rng, cb["width"])
        d, side = float(cb["depth"]), float(cb["beyond_road"])
        b.box([_uni(rng, [-rh - side, rh + side]), walk_y, zc + d / 2], (wdt, _uni(rng, sc["building_height"]), d),
              _uni(rng, cb["yaw"]), "building", top=False)

    def car(x: float, z: float, yaw: float, speed: float = 0.0) -> None:
        w, l = _uni(rng, sh["car"]["width"]), _uni(rng, sh["car"]["length"])
        clear, hb, hc = (_uni(rng, sh["car"][k]) for k in ("clearance", "body_height", "cabin_height"))
        R = _rot_y(yaw)
        vel = R @ np.array([0, 0, speed])
        paint = b.material("vehicle")
        b.box([x, ground_y - clear, z], (w, hb, l), yaw, "vehicle", paint, vel)
        off = R @ np.array([0, 0, _uni(rng, sh["car"]["cabin_offset"])])
        b.box([x + off[0], ground_y - clear - hb, z + off[2]], (w * 0.92, hc, l * _uni(rng, sh["car"]["cabin_length"])), yaw,
              "glass", velocity=vel)
        for a in (-0.32, 0.32):  # axles with tyres
            o = R @ np.array([0, 0, a * l])
            b.box([x + o[0], ground_y, z + o[2]], (w * 0.95, clear + 0.2, 0.6), yaw, "tyre", velocity=vel)
        if -rh < x < rh:  # a soft shadow on the road, cast away from the sun
            off = sun_dir * min(6.0, 0.5 * (clear + hb + hc) / sun_tan)
            road_params["shadows"].append((x + off[0], z + off[1], w / 2 + 0.15, l / 2 + 0.15, yaw, vel[0], vel[2],
                                           shadow_k * 0.85))

    lane_x = [lane_w * (i + 0.5 - n_lanes / 2) for i in range(n_lanes)] or [0.0]  # centred, as the markings
    for _ in range(_int(rng, sc["cars"])):
        x = float(rng.choice(lane_x)) + _uni(rng, sh["car"]["lane_jitter"])
        car(x, _loguni(rng, z_min + 2.6, 0.6 * far), _uni(rng, sh["car"]["lane_yaw"]), _uni(rng, cfg["drive"]["car_speed"]))
    for _ in range(_int(rng, sc["parked_cars"])):
        s = float(rng.choice([-1.0, 1.0]))
        x = s * (rh - _uni(rng, sh["car"]["parked_inset"]))
        car(x, _loguni(rng, z_min + 4.0, 0.7 * far), _uni(rng, sh["car"]["parked_yaw"]))

    def place_z(lo: float = 0.0) -> float:  # log-uniform depth: near objects as often as far ones
        return _loguni(rng, max(z_min + 1.0, lo), 0.8 * far)

    # poles with signs, trees, fences, wires: thin structures at many depths
    for _ in range(_int(rng, sc["poles"])):
        s = float(rng.choice([-1.0, 1.0]))
        x, z = s * (rh + _uni(rng, [sh["pole"]["kerb_gap"], sw])), place_z(3.0)
        t = _uni(rng, sh["pole"]["thickness"])
        ht = _uni(rng, sh["pole"]["height"])
        b.box([x, walk_y, z], (t, ht, t), _uni(rng, sh["yaw"]), "pole")
        if rng.random() < float(sc["signs_prob"]):
            sg = sh["sign"]
            sw_, sh_ = _uni(rng, sg["width"]), _uni(rng, sg["height"])
            b.quad_facing([x - s * sw_ / 2, walk_y - ht + sh_ / 2 + _uni(rng, sg["raise"]), z - t], sw_, sh_,
                          _uni(rng, sg["yaw"]), "sign", shape=str(rng.choice(["rect", "ellipse"])))
    for _ in range(_int(rng, sc["trees"])):
        s = float(rng.choice([-1.0, 1.0]))
        tc = sh["tree"]
        x, z = s * (rh + _uni(rng, [tc["kerb_gap"], sw + tc["beyond_sidewalk"]])), place_z(4.0)
        tr = _uni(rng, tc["trunk"])
        ht = _uni(rng, tc["trunk_height"])
        b.box([x, walk_y, z], (tr, ht, tr), _uni(rng, sh["yaw"]), "bark")
        cw, ch = _uni(rng, tc["crown_width"]), _uni(rng, tc["crown_height"])
        leaves = b.material("vegetation")
        for yaw in (_uni(rng, tc["crown_yaw"][0]), _uni(rng, tc["crown_yaw"][1])):
            params = tuple(float(p) for _ in range(4) for p in (rng.uniform(0.05, 0.25), rng.uniform(-6, 6),
                                                                rng.uniform(-6, 6), rng.uniform(0, 2 * math.pi)))
            b.quad_facing([x, walk_y - ht - ch / 2 + 0.5, z], cw, ch, yaw, "vegetation", leaves, shape="blob",
                          shape_params=params)
    for _ in range(_int(rng, sc["fences"])):
        s = float(rng.choice([-1.0, 1.0]))
        fc = sh["fence"]
        x, z, L = s * (rh + sw - 0.05), place_z(), _uni(rng, fc["length"])
        ht = _uni(rng, fc["height"])
        b.add([x, walk_y - ht, z], Z, Y, (L, ht), [-s, 0, 0], "pole", shape="fence",
              shape_params=(_uni(rng, fc["spacing"]), _uni(rng, fc["bar"]), _uni(rng, fc["rail"])))
    for _ in range(_int(rng, sc["wires"])):
        z, ht, th = place_z(8.0), _uni(rng, sh["wire"]["height"]), _uni(rng, sh["wire"]["thickness"])
        U = _unit([1.0, _uni(rng, sh["wire"]["sag"]), _uni(rng, sh["wire"]["slant"])])
        Vw = _unit(Y - (Y @ U) * U)
        b.add([-40.0, ground_y - ht, z], U, Vw, (80.0, th), -Z, "pole")

    # clutter on the sidewalks (billboards, crates) and randomly posed planes in the air
    for _ in range(_int(rng, sc["clutter"])):
        s = float(rng.choice([-1.0, 1.0]))
        cl = sh["clutter"]
        x, z = s * (rh + _uni(rng, [cl["kerb_gap"], sw + cl["beyond_sidewalk"]])), place_z(3.0)
        if rng.random() < float(cl["box_prob"]):
            b.box([x, walk_y, z], (_uni(rng, cl["box"]), _uni(rng, cl["box"]), _uni(rng, cl["box"])),
                  _uni(rng, sh["yaw"]), "clutter")
        else:
            wq, hq = _uni(rng, cl["billboard_width"]), _uni(rng, cl["billboard_height"])
            b.quad_facing([x, walk_y - hq / 2 - _uni(rng, cl["raise"]), z], wq, hq, _uni(rng, cl["billboard_yaw"]),
                          "clutter")
    for _ in range(_int(rng, sc["floating"])):
        z = _loguni(rng, z_min + 1.5, float(sh["floating"]["max_depth"]))
        fl = sh["floating"]
        c = np.array([_uni(rng, fl["across"]) * z, _uni(rng, fl["up"]) * z + 0.5 * h, z])
        n = _unit([rng.normal(0, 0.5), rng.normal(0, 0.4), -1.0])
        U = _unit(np.cross(n, rng.normal(size=3)))
        V = np.cross(n, U)
        wq, hq = _uni(rng, sh["floating"]["size"]), _uni(rng, sh["floating"]["size"])
        b.add(c - U * wq / 2 - V * hq / 2, U, V, (wq, hq), n, "floating", shape=str(rng.choice(["rect", "ellipse"])))

    # far backdrop: hills / tree line up to the horizon (its bottom edge meets the ground plane)
    hmax = _uni(rng, sh["backdrop_height"]) * D
    rc = sh["ridge"]  # the skyline: a base height and sinusoids of rising frequency and falling amplitude
    ridge = [hmax * _uni(rng, rc["base"])]
    for k in range(int(rc["harmonics"])):
        ridge += [hmax * _uni(rng, rc["amplitude"]) / (k + 1), _uni(rng, rc["frequency"]) * (k + 1) * 6 / D,
                  _uni(rng, rc["phase"])]
    b.add([-wide, ground_y - hmax, D], X, Y, (2 * wide, hmax), -Z, "backdrop", shape="ridge", shape_params=tuple(ridge))

    app = cfg["appearance"]
    clouds = bank.matching("proc:clouds")
    world = World(b.surfaces, np.asarray(app["sky_top"], np.float32), np.asarray(app["sky_horizon"], np.float32),
                  clouds[int(rng.integers(len(clouds)))] if clouds else "", float(rng.uniform(0.0, 0.6)),
                  (b.light * (b.ambient + b.sun_int)).astype(np.float32))
    return world, h


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random 3D rotation (from a random unit quaternion)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _cuboid(b: "_Builder", centre: np.ndarray, R: np.ndarray, size: Sequence[float], cls: str, mat: dict) -> None:
    """A box of ``size`` (along R's columns) centred at ``centre``: six closed faces, normals outward."""
    half = np.asarray(size, np.float64) / 2
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        for sgn in (-1.0, 1.0):
            n = sgn * R[:, k]
            U, V = R[:, i], R[:, j]
            if sgn < 0:  # keep (U, V, n) consistent for the texture only; geometry is the same either way
                U = -U
            origin = centre + n * half[k] - U * half[i] - V * half[j]
            b.add(origin, U, V, (2 * half[i], 2 * half[j]), n, cls, mat, closed=True)


def _prism(b: "_Builder", centre: np.ndarray, R: np.ndarray, radius: float, height: float, cls: str, mat: dict,
           sides: int = 8) -> None:
    """An upright (along R's third column) ``sides``-gon prism: side faces and two end caps."""
    axis = R[:, 2]
    side = 2 * radius * math.sin(math.pi / sides)
    apothem = radius * math.cos(math.pi / sides)
    for k in range(sides):
        a = 2 * math.pi * (k + 0.5) / sides
        n = math.cos(a) * R[:, 0] + math.sin(a) * R[:, 1]
        t = -math.sin(a) * R[:, 0] + math.cos(a) * R[:, 1]
        origin = centre + n * apothem - t * side / 2 - axis * height / 2
        b.add(origin, t, axis, (side, height), n, cls, mat, closed=True)
    for sgn in (-1.0, 1.0):  # caps: the inscribed ellipse of the polygon's bounding square (a close fit)
        origin = centre + sgn * axis * height / 2 - R[:, 0] * apothem - R[:, 1] * apothem
        b.add(origin, R[:, 0], R[:, 1], (2 * apothem, 2 * apothem), sgn * axis, cls, mat, shape="ellipse", closed=True)


def build_objects_world(rng: np.random.Generator, cfg: Mapping[str, Any], rig: StereoRig,
                        bank: TextureBank | None = None) -> World:
    """A Scene Flow-like scene: random boxes, thin rods, prisms and slanted planes at random poses
    and depths (close range, large disparities) before a slanted textured wall, optionally over a
    floor; photo, procedural and flat materials. Every surface is planar, so truth stays exact."""
    bank = bank or scene_bank(cfg)
    oc = cfg["objects"]
    b = _Builder(rng, cfg, bank)
    f_full, B = float(cfg["rig"]["f"]), float(cfg["rig"]["baseline"])
    W, H = float(cfg["rig"]["width"]), float(cfg["rig"]["height"])
    z_min = f_full * B / float(oc["max_disparity"]) * 1.02
    far = float(oc["far"])
    D = _uni(rng, oc["background_distance"])
    half_w, half_h = 0.75 * W / f_full * D, 0.75 * H / f_full * D
    n = _unit([rng.normal(0, 0.25), rng.normal(0, 0.15), -1.0])
    U = _unit(np.cross([0.0, 1.0, 0.0], n))
    V = np.cross(n, U)
    wall_mat = b.material(str(rng.choice(["building", "clutter", "floating"])))
    # the wall and shelf options draw from their own generator: scenes without them stay as they were
    wall_rng = np.random.default_rng(int(wall_mat["offset"][1] * 1e6))
    if wall_rng.random() < float(oc["wall_flat_prob"]):
        flat = bank.matching("proc:flat")
        if flat:
            lo, hi = oc["wall_flat_brightness"]
            wall_mat = dict(wall_mat, texture=flat[int(wall_rng.integers(len(flat)))],
                            colour=(np.asarray(wall_mat["colour"]) * _loguni(wall_rng, lo, hi)).astype(np.float32))
    wall_centre = np.array([0.0, 0.0, D])
    b.add(wall_centre - U * half_w * 1.3 - V * half_h * 1.3, U, V, (2.6 * half_w, 2.6 * half_h), n, "building", wall_mat)
    if rng.random() < float(oc["floor_prob"]):
        y = _uni(rng, oc["floor_depth"])
        b.add([-3 * half_w, y, 0.5], [1.0, 0, 0], [0, 0, 1.0], (6 * half_w, D * 1.5), [0, -1.0, 0], "road")
    kinds = list(oc["kinds"])
    probs = np.asarray([float(oc["kinds"][k]) for k in kinds])
    for _ in range(_int(rng, oc["count"])):
        z = _loguni(rng, z_min, min(far, 0.9 * D))
        px, py = rng.uniform(-0.1, 1.1) * W, rng.uniform(-0.1, 1.1) * H
        centre = np.array([(px - W / 2) * z / f_full, (py - H / 2) * z / f_full, z])
        cls = str(rng.choice(["clutter", "floating", "building", "vehicle"]))
        mat = b.material(cls)
        if rng.random() < float(oc["flat_prob"]):
            mat["texture"] = bank.matching("proc:flat")[0] if bank.matching("proc:flat") else mat["texture"]
        kind = kinds[int(rng.choice(len(kinds), p=probs / probs.sum()))]
        ext = z * _uni(rng, oc["size"])
        R = _random_rotation(rng)
        if kind == "box":
            size = ext * rng.uniform(*oc["box_sides"], 3)
            centre[2] = max(centre[2], z_min + np.linalg.norm(size) / 2)
            _cuboid(b, centre, R, size, cls, mat)
        elif kind == "rod":
            t = z * _uni(rng, oc["rod_thickness"])
            size = (t, t, ext * rng.uniform(*oc["rod_length"]))
            centre[2] = max(centre[2], z_min + size[2] / 2)
            _cuboid(b, centre, R, size, cls, mat)
        elif kind == "prism":
            r, hgt = ext * rng.uniform(*oc["prism_radius"]), ext * rng.uniform(*oc["prism_height"])
            centre[2] = max(centre[2], z_min + math.hypot(r, hgt / 2))
            _prism(b, centre, R, r, hgt, cls, mat)
        else:  # a slanted plane, its lit side towards the cameras
            nrm = _unit([rng.normal(0, 0.6), rng.normal(0, 0.6), -1.0])
            Up = _unit(np.cross(nrm, rng.normal(size=3)))
            Vp = np.cross(nrm, Up)
            wq, hq = ext * rng.uniform(*oc["plane_sides"]), ext * rng.uniform(*oc["plane_sides"])
            centre[2] = max(centre[2], z_min + math.hypot(wq, hq) / 2)
            b.add(centre - Up * wq / 2 - Vp * hq / 2, Up, Vp, (wq, hq), nrm, cls, mat,
                  shape=str(rng.choice(["rect", "ellipse"])))
    _shelves(b, wall_rng, oc, wall_centre, U, V, n, D, half_w, half_h)
    app = cfg["appearance"]
    return World(b.surfaces, np.asarray(app["sky_top"], np.float32), np.asarray(app["sky_horizon"], np.float32),
                 "", 0.0, (b.light * (b.ambient + b.sun_int)).astype(np.float32))


def _shelves(b: "_Builder", rng: np.random.Generator, oc: Mapping[str, Any], centre: np.ndarray, U: np.ndarray,
             V: np.ndarray, n: np.ndarray, D: float, half_w: float, half_h: float) -> None:
    """Thin horizontal boards standing out of the wall (centre ``centre``, axes U across, V down, normal
    ``n`` towards the cameras): long low-texture edges along the rows, where stereo has least to match."""
    flat = b.bank.matching("proc:flat")
    for _ in range(_int(rng, oc["shelves"])):
        t, depth = D * _uni(rng, oc["shelf_thickness"]), D * _uni(rng, oc["shelf_depth"])
        width = half_w * _uni(rng, oc["shelf_width"])
        mat = b.material(str(rng.choice(["building", "clutter"])))
        if flat and rng.random() < float(oc["shelf_flat_prob"]):
            mat["texture"] = flat[int(rng.integers(len(flat)))]
        c = centre + U * rng.uniform(-1.0, 1.0) * half_w + V * rng.uniform(-0.95, 0.95) * half_h + n * depth / 2
        R = np.stack([U, V, n], axis=1)  # columns: the board's length, thickness and depth axes
        _cuboid(b, c, R, (width, t, depth), "clutter", mat)


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------
def _draw_cameras(rng: np.random.Generator, cfg: Mapping[str, Any]) -> tuple[CameraResponse, CameraResponse]:
    p = cfg["photometric"]
    exposure = _uni(rng, p["exposure"])
    # white balance of the scene (both cameras), then the right camera's own deviation
    wb = np.clip(1.0 + rng.normal(0, float(p["white_balance_std"]), 3), 0.6, 1.4)
    gain = (np.asarray(p["gain"], np.float64) * wb).astype(np.float32)
    cams = []
    for side in range(2):
        g = gain.copy()
        e = exposure
        if side == 1:
            g = g * np.clip(1.0 + rng.normal(0, float(p["right_gain_std"]), 3), 0.5, 1.5).astype(np.float32)
            e = e * _uni(rng, p["right_exposure"])
        cams.append(CameraResponse(e, g, _uni(rng, p["vignetting"]), _uni(rng, p["blur_sigma"]),
                                   _uni(rng, p["noise_sigma"]), _uni(rng, p["gamma"])))
    return cams[0], cams[1]


def _frame_sample(world: World, rig: StereoRig, cams, R_cw, C, time_s, rng_noise, cfg, seed, frame) -> StereoSample:
    bank = scene_bank(cfg)
    scale = rig.width / float(cfg["rig"]["width"])
    rngs = rng_noise.spawn(2)  # one noise stream per view: deterministic whichever thread runs first
    post = [lambda img, k=k: expose(img, cams[k], rig, rngs[k], scale) for k in range(2)]
    left, right, dl, dr, occ = render_views(world, rig, R_cw, C, time_s, bank, float(cfg["lod_bias"]), post,
                                            int(cfg.get("threads", 2)))
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R_cw, C
    return StereoSample(left, right, dl, dr, occ, rig, seed, frame, cfg["domain"], pose)


def render_pair(seed: int, cfg: Mapping[str, Any] | None = None, domain: str | None = None) -> StereoSample:
    """One random street scene seen by the configured rig (deterministic by ``seed``).

    ``cfg``: overrides of ``config/synthetic.yaml`` (nested dict, unknown keys are an error);
    ``domain``: ``default`` / ``shifted`` (or ``cfg['domain']``).
    """
    cfg = synthetic_config(cfg, domain)
    rig = make_rig(cfg)
    rng = np.random.default_rng([int(seed), 0])
    family = cfg.get("family", "street")
    if family == "objects":
        world = build_objects_world(rng, cfg, rig)
        cams = _draw_cameras(rng, cfg)
        return _frame_sample(world, rig, cams, np.eye(3), np.zeros(3), 0.0, np.random.default_rng([int(seed), 1]), cfg,
                             int(seed), 0)
    if family != "street":
        raise ConfigError(f"unknown synthetic family {family!r} (known: street, objects)")
    world, h = build_world(rng, cfg, rig)
    cams = _draw_cameras(rng, cfg)
    c = cfg["camera"]
    R_cw = rotation_cw(0.0, math.radians(_uni(rng, c["pitch_deg"])), math.radians(_uni(rng, c["roll_deg"])))
    return _frame_sample(world, rig, cams, R_cw, np.zeros(3), 0.0, np.random.default_rng([int(seed), 1]), cfg, int(seed), 0)


def render_drive(n_frames: int, seed: int, cfg: Mapping[str, Any] | None = None,
                 domain: str | None = None) -> Iterator[StereoSample]:
    """``n_frames`` consecutive pairs of a drive through one world: smooth forward motion along the
    road with a gentle yaw and lateral sway (``drive`` settings), cars moving in their lanes.
    The same cameras (gains, vignetting) throughout; fresh noise per frame."""
    if n_frames < 0:
        raise ValueError(f"n_frames must be >= 0, got {n_frames}")
    cfg = synthetic_config(cfg, domain)
    rig = make_rig(cfg)
    rng = np.random.default_rng([int(seed), 0])
    dv = cfg["drive"]
    fps = float(dv["fps"])
    speed = _uni(rng, dv["speed"])
    length = speed * n_frames / fps + 5.0
    world, h = build_world(rng, cfg, rig, length=length)
    cams = _draw_cameras(rng, cfg)
    c = cfg["camera"]
    pitch, roll = math.radians(_uni(rng, c["pitch_deg"])), math.radians(_uni(rng, c["roll_deg"]))
    amp = math.radians(_uni(rng, dv["yaw_amplitude_deg"]))
    period = _uni(rng, dv["yaw_period_s"])
    lat = _uni(rng, dv["lateral_amplitude"])
    ph = float(rng.uniform(0, 2 * math.pi))
    for i in range(n_frames):
        ts = i / fps
        # lateral sway x(t) = lat * sin(w t + ph); heading follows it plus a small yaw oscillation
        wv = 2 * math.pi / period
        yaw = amp * math.sin(wv * ts + ph + 1.0) + math.atan2(lat * wv * math.cos(wv * ts + ph), speed)
        C = np.array([lat * math.sin(wv * ts + ph), 0.0, speed * ts])
        R_cw = rotation_cw(yaw, pitch, roll)
        yield _frame_sample(world, rig, cams, R_cw, C, ts, np.random.default_rng([int(seed), 2, i]), cfg, int(seed), i)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m cot_stereo_ros.synthetic.scenes OUT_DIR [--pairs N] [--seed S] [--scale F]
    [--domain D] [--drive] [--family street|objects] [--set KEY=VALUE ...]``: write scenes (or one drive)
    as a synthetic dataset folder; ``--set`` overrides config/synthetic.yaml (``--set objects.flat_prob=0.5``)."""
    import argparse
    from pathlib import Path

    from cot_stereo_ros.datasets.readers import save_synthetic_folder

    p = argparse.ArgumentParser(prog="python -m cot_stereo_ros.synthetic.scenes",
                                description="Write procedural stereo scenes with exact ground truth to a folder.")
    p.add_argument("out", help="output folder (must not exist or be empty)")
    p.add_argument("--pairs", type=int, default=10, help="number of pairs (default 10)")
    p.add_argument("--seed", type=int, default=0, help="first scene seed (scenes seed, seed+1, ...)")
    p.add_argument("--scale", type=float, default=1.0, help="render_scale (1.0 = 1242x375)")
    p.add_argument("--domain", default=None, help="domain preset (default, shifted)")
    p.add_argument("--drive", action="store_true", help="consecutive frames of one drive instead of independent scenes")
    p.add_argument("--family", choices=("street", "objects"), default=None,
                   help="scene family: street (the driving world, default) or objects (Scene Flow-like random objects)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config/synthetic.yaml setting, e.g. --set objects.flat_prob=0.5 (repeatable)")
    a = p.parse_args(argv)
    out = Path(a.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(f"{out}: already exists and is not an empty folder")
    if a.pairs < 1:
        raise ConfigError(f"--pairs must be >= 1, got {a.pairs}")
    cfg = {**parse_overrides(a.set), "render_scale": a.scale, **({"family": a.family} if a.family else {})}
    if a.drive and a.family == "objects":
        raise ConfigError("--drive renders the street family only")
    c = synthetic_config(cfg, a.domain)
    make_rig(c)  # bad settings (and unreadable photo folders) fail before anything is written
    scene_bank(c)
    samples = (render_drive(a.pairs, a.seed, cfg, a.domain) if a.drive
               else (render_pair(a.seed + i, cfg, a.domain) for i in range(a.pairs)))
    save_synthetic_folder(samples, out)
    logging.getLogger(__name__).info(f"wrote {a.pairs} pair(s) to {out}")
    return 0


if __name__ == "__main__":
    import sys

    from cot_stereo_ros.cli_common import run_cli

    sys.exit(run_cli(main))

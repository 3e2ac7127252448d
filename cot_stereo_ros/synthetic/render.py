"""The planar stereo renderer behind the synthetic scenes: exact disparity, occlusion, texture.

The world is a set of planar surfaces (3D rectangles with an analytic shape mask in their own
(u, v) frame: rectangle, ellipse, fence bars, ridge, ragged blob), so for a rectified pair
everything is exact and cheap:

- a plane seen through a pinhole camera has inverse depth, hence disparity, affine in the pixel
  (``d = a*x + b*y + c``), and so are ``u*d``, ``v*d`` and texel coordinates times ``d``; the
  right camera is the left one moved by the baseline along x, so a 3D point has the same depth Z
  in both views and ``d = f * B / Z`` in both;
- each view is rendered by a z-buffer over the surfaces (numpy, vectorised over the pixels of
  each surface's bounding box, nearest surfaces first): the largest disparity wins a pixel;
- texture coordinates live on the surface, so the same 3D point has the same colour in both
  views; textures are mip-mapped and sampled trilinearly at the pixel's footprint from one atlas;
- ``occ_left`` is geometric: a left pixel is occluded when the 3D point it sees is hidden from the
  right camera by a nearer surface (tested exactly at the continuous right coordinate
  ``x - d``), or when ``x - d`` falls outside ``[0, width - 1]`` (out of view).

The camera model (exposure, per-channel gain, vignetting, blur, noise, gamma) is applied per
view afterwards (``expose``). ``render_surfaces`` renders a list of ``Surface`` (tests use it).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Sequence

import cv2
import numpy as np

from cot_stereo_ros.synthetic.textures import TextureAtlas, TextureBank, texture_bank
from cot_stereo_ros.geometry import StereoRig

NEAR = 0.05  # metres: surfaces nearer than this to a camera are not drawn


@dataclasses.dataclass
class Surface:
    """A planar patch: points ``origin + u * u_axis + v * v_axis``, 0 <= u <= size[0], 0 <= v <= size[1].

    ``normal`` is the lit (outward) side. ``shape`` restricts the rectangle: ``rect``; ``ellipse``;
    ``fence`` (params: period, bar width, rail height); ``ridge`` (params: flat list of
    (amplitude, frequency, phase) triples and a mean height: covered below the ridge line);
    ``blob`` (ellipse with a ragged edge: params (a1, fu1, fv1, ph1, ...)). ``closed`` surfaces
    (faces of boxes) are culled when both cameras see their back.
    """

    origin: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    size: tuple[float, float]
    normal: np.ndarray
    texture: str = "proc:flat:0"
    density: float = 50.0  # texels per metre
    rotation: float = 0.0  # texture rotation, radians
    offset: tuple[float, float] = (0.0, 0.0)
    colour: np.ndarray = dataclasses.field(default_factory=lambda: np.ones(3, np.float32))
    saturation: float = 1.0
    shape: str = "rect"
    shape_params: tuple = ()
    decal: str | None = None
    decal_params: tuple = ()
    velocity: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    closed: bool = False
    gloss: float = 0.0  # share of a mirror reflection of the sky and ground (car paint, glass): view-dependent


@dataclasses.dataclass
class World:
    surfaces: list[Surface]
    sky_top: np.ndarray
    sky_horizon: np.ndarray
    clouds: str
    cloud_amount: float
    light: np.ndarray  # light colour multiplier of the sky


@dataclasses.dataclass
class _Layer:
    """A surface in camera coordinates (left camera at the origin)."""

    src: Surface
    O: np.ndarray
    U: np.ndarray
    V: np.ndarray
    n: np.ndarray
    decal_params: Any = None  # the surface's, moved to this frame's time (car shadows)


@dataclasses.dataclass
class _ViewForms:
    """Per-view affine forms of every layer, rows (a, b, c) meaning ``a*x + b*y + c`` at pixel (x, y).

    For a plane, disparity ``d``, ``u*d``, ``v*d`` and texel coordinates times ``d`` are all
    affine in the pixel (inverse depth is), so coverage and texture coordinates need no per-pixel
    ray casting: ``u = (u*d) / d``. ``ok``: false where the plane passes through the camera centre.
    """

    D: np.ndarray   # (L, 3)
    UD: np.ndarray  # (L, 3)
    VD: np.ndarray  # (L, 3)
    SD: np.ndarray  # (L, 3) texel s times d
    TD: np.ndarray  # (L, 3) texel t times d
    ok: np.ndarray  # (L,) bool
    height: int     # image rows
    spans: dict = dataclasses.field(default_factory=dict)  # layer -> row spans of every image row (_row_spans)


def _view_forms(layers: list[_Layer], cam_x: float, rig: StereoRig) -> _ViewForms:
    f, cx, cy, fB = rig.fx, rig.cx, rig.cy, rig.fx * rig.baseline
    C = np.array([cam_x, 0.0, 0.0])
    if not layers:
        z = np.zeros((0, 3))
        return _ViewForms(z, z, z, z, z, np.zeros(0, bool), rig.height)
    O = np.stack([L.O for L in layers])
    n = np.stack([L.n for L in layers])
    U = np.stack([L.U for L in layers])
    V = np.stack([L.V for L in layers])
    k = np.einsum("ij,ij->i", n, O - C)
    ok = np.abs(k) > 1e-9
    k = np.where(ok, k, 1.0)
    cu = np.einsum("ij,ij->i", C - O, U)
    cv = np.einsum("ij,ij->i", C - O, V)

    def aff(a: np.ndarray) -> np.ndarray:  # a . ((x - cx)/f, (y - cy)/f, 1) as (a, b, c) per row
        return np.stack([a[:, 0] / f, a[:, 1] / f, a[:, 2] - a[:, 0] * cx / f - a[:, 1] * cy / f], axis=1)

    D = aff(n * (fB / k)[:, None])
    UD = cu[:, None] * D + aff(U * fB)
    VD = cv[:, None] * D + aff(V * fB)
    src = [L.src for L in layers]
    dens = np.array([s.density for s in src])[:, None]
    rot = np.array([s.rotation for s in src])[:, None]
    off = np.array([s.offset for s in src])
    SD = dens * (np.cos(rot) * UD - np.sin(rot) * VD) + off[:, :1] * D
    TD = dens * (np.sin(rot) * UD + np.cos(rot) * VD) + off[:, 1:] * D
    return _ViewForms(D, UD, VD, SD, TD, ok, rig.height)


def _shape_mask(s: Surface, u: np.ndarray, v: np.ndarray) -> np.ndarray | None:
    if s.shape == "rect":
        return None
    Lu, Lv = s.size
    if s.shape == "ellipse":
        return ((u / Lu * 2 - 1) ** 2 + (v / Lv * 2 - 1) ** 2) <= 1.0
    if s.shape == "fence":
        period, bar, rail = s.shape_params
        return ((u - np.floor(u / period) * period) < bar) | (v < rail) | (v > Lv - rail) | (np.abs(v - 0.5 * Lv) < 0.5 * rail)
    if s.shape == "ridge":
        p = s.shape_params
        top = np.full_like(u, p[0])
        for i in range(1, len(p), 3):
            top = top + p[i] * np.sin(p[i + 1] * u + p[i + 2])
        return v >= (Lv - top)  # v grows downwards: covered below the ridge line
    if s.shape == "blob":
        p = s.shape_params
        un, vn = u / Lu, v / Lv
        r = (un * 2 - 1) ** 2 + (vn * 2 - 1) ** 2
        for i in range(0, len(p), 4):
            r = r + p[i] * np.sin(p[i + 1] * un * 6.283 + p[i + 2] * vn * 6.283 + p[i + 3])
        return r <= 1.0
    raise ValueError(f"unknown surface shape {s.shape!r}")


def float32_inwards(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 interval bounds as float32: ``lo`` up to the smallest float32 >= lo, ``hi`` down to
    the largest float32 <= hi. For every float32 x, ``lo <= x <= hi`` then reads the same with
    either pair (x is compared exactly in float64; no float32 lies strictly between)."""
    with np.errstate(over="ignore"):
        lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)
    lo32 = np.where(lo32 < lo, np.nextafter(lo32, np.float32(np.inf)), lo32)
    hi32 = np.where(hi32 > hi, np.nextafter(hi32, np.float32(-np.inf)), hi32)
    return lo32, hi32


def _compute_spans(forms: _ViewForms, idx: Sequence[int], sizes: np.ndarray) -> None:
    """Row spans (see ``_row_spans``) of layers ``idx`` (sizes (K, 2): Lu, Lv) for every image row,
    in one batch, into ``forms.spans``."""
    i = np.asarray(idx, np.intp)
    Lu, Lv = sizes[:, 0:1], sizes[:, 1:2]
    D, UD, VD = forms.D[i], forms.UD[i], forms.VD[i]
    G = np.stack([D, UD, Lu * D - UD, VD, Lv * D - VD], axis=1)  # (K, 5, 3): A, b, c
    y = np.arange(forms.height, dtype=np.float64).reshape(1, 1, -1)
    B = G[:, :, 1:2] * y + G[:, :, 2:3]  # (K, 5, rows)
    A = G[:, :, 0:1]
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = -B / A
    lo = np.where(A > 0, bound, -np.inf).max(axis=1)
    hi = np.where(A < 0, bound, np.inf).min(axis=1)
    hi = np.where(((A == 0) & (B < 0)).any(axis=1), -np.inf, hi)  # x-independent condition fails
    lo32, hi32 = float32_inwards(lo, hi)
    for k, j in enumerate(i.tolist()):
        forms.spans[j] = (lo32[k, :, None], hi32[k, :, None])


def _row_spans(forms: _ViewForms, i: int, y0: int, y1: int, size: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Per row y in [y0, y1], the x interval [xl, xr] where the ray hits the patch's rectangle in
    front of the camera: d > 0, 0 <= u*d <= Lu*d, 0 <= v*d <= Lv*d. Each condition is affine in the
    pixel, A x + B(y) >= 0, so per row it bounds x from one side (float64, rows only).

    Computed once per layer and view for all image rows (the z-buffer computes those of all its
    large layers in one batch; the occlusion test asks for the same ones again) and returned as
    float32 (rows x 1) bounds rounded inwards (xl up, xr down to the nearest float32), so that a
    float32 x compares exactly as against the float64 bounds, at float32 speed."""
    if i not in forms.spans:
        _compute_spans(forms, [i], np.array([size], np.float64))
    lo, hi = forms.spans[i]
    return lo[y0:y1 + 1], hi[y0:y1 + 1]


SPAN_MIN_AREA = 4096  # pixels: larger blocks test coverage by row spans, smaller ones per pixel


def _coverage(L: _Layer, forms: _ViewForms, i: int, x: np.ndarray, ys: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Pixels (x, ys broadcast; ys a column of consecutive image rows; d their disparity) whose
    ray hits the patch in front of the camera, 0 <= u <= Lu, 0 <= v <= Lv, and inside the shape
    mask for other shapes than ``rect``. The same conditions two ways: per row spans for large
    blocks, per pixel for small ones."""
    s = L.src
    Lu, Lv = s.size
    ud = vd = None
    if d.size >= SPAN_MIN_AREA:
        lo, hi = _row_spans(forms, i, int(ys[0, 0]), int(ys[-1, 0]), s.size)
        cov = (x >= lo) & (x <= hi)
    else:
        ud, vd = _affine(forms.UD[i], x, ys), _affine(forms.VD[i], x, ys)
        cov = (d > 0) & (ud >= 0) & (vd >= 0) & (ud <= np.float32(Lu) * d) & (vd <= np.float32(Lv) * d)
    if s.shape != "rect" and cov.any():
        if ud is None:
            ud, vd = _affine(forms.UD[i], x, ys), _affine(forms.VD[i], x, ys)
        with np.errstate(divide="ignore", invalid="ignore"):
            cov &= _shape_mask(s, ud / d, vd / d)
    return cov


def _affine(c: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``a*x + b*y + c`` in float32 (x, y broadcast)."""
    a, b, e = (np.float32(v) for v in c)
    return a * x + (b * y + e)


def _bbox(L: _Layer, cam_x: float, f: float, cx: float, cy: float, W: int, H: int):
    """(x0, x1, y0, y1, z_near): integer pixel bounding box of a layer in a camera at
    (cam_x, 0, 0) and the nearest depth of its visible part, or None when it is out of view."""
    Lu, Lv = L.src.size
    C = np.array([cam_x, 0.0, 0.0])
    pts = [L.O + a * Lu * L.U + b_ * Lv * L.V - C for a, b_ in ((0, 0), (1, 0), (1, 1), (0, 1))]
    poly = []  # clip the quad against z >= NEAR (Sutherland-Hodgman, one plane)
    for i in range(4):
        p, q = pts[i], pts[(i + 1) % 4]
        if p[2] >= NEAR:
            poly.append(p)
        if (p[2] >= NEAR) != (q[2] >= NEAR):
            a = (NEAR - p[2]) / (q[2] - p[2])
            poly.append(p + a * (q - p))
    if not poly:
        return None
    P = np.array(poly)
    xs = f * P[:, 0] / P[:, 2] + cx
    ys = f * P[:, 1] / P[:, 2] + cy
    x0, x1 = max(0, math.floor(xs.min()) - 1), min(W - 1, math.ceil(xs.max()) + 1)
    y0, y1 = max(0, math.floor(ys.min()) - 1), min(H - 1, math.ceil(ys.max()) + 1)
    if x0 > x1 or y0 > y1:
        return None
    return x0, x1, y0, y1, float(P[:, 2].min())  # the largest disparity is at a vertex


def _bboxes(layers: list[_Layer], cam_x: float, rig: StereoRig) -> list[Any]:
    """``_bbox`` of every layer; layers wholly in front of the camera are done at once."""
    if not layers:
        return []
    W, H, f, cx, cy = rig.width, rig.height, rig.fx, rig.cx, rig.cy
    O = np.stack([L.O for L in layers])
    U = np.stack([L.U * L.src.size[0] for L in layers])
    V = np.stack([L.V * L.src.size[1] for L in layers])
    O = O - np.array([cam_x, 0.0, 0.0])
    P = np.stack([O, O + U, O + U + V, O + V], axis=1)  # (L, 4, 3)
    front = (P[:, :, 2] >= NEAR).all(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        xs = f * P[:, :, 0] / P[:, :, 2] + cx
        ys = f * P[:, :, 1] / P[:, :, 2] + cy
    x0 = np.maximum(0, np.floor(xs.min(axis=1)) - 1)
    x1 = np.minimum(W - 1, np.ceil(xs.max(axis=1)) + 1)
    y0 = np.maximum(0, np.floor(ys.min(axis=1)) - 1)
    y1 = np.minimum(H - 1, np.ceil(ys.max(axis=1)) + 1)
    zmin = P[:, :, 2].min(axis=1)
    out: list[Any] = []
    for i, L in enumerate(layers):
        if not front[i]:
            out.append(_bbox(L, cam_x, f, cx, cy, W, H))
        elif x0[i] > x1[i] or y0[i] > y1[i]:
            out.append(None)
        else:
            out.append((int(x0[i]), int(x1[i]), int(y0[i]), int(y1[i]), float(zmin[i])))
    return out


def _zbuffer(layers: list[_Layer], forms: _ViewForms, cam_x: float, rig: StereoRig):
    """Per-pixel nearest layer of one view: (disparity HxW float32, layer id HxW int32 with -1 =
    sky, per-layer bounding boxes)."""
    W, H = rig.width, rig.height
    disp = np.zeros((H, W), np.float32)
    ids = np.full((H, W), -1, np.int32)
    boxes = [bb if ok else None for bb, ok in zip(_bboxes(layers, cam_x, rig), forms.ok)]
    large = [i for i, bb in enumerate(boxes) if bb is not None and (bb[1] - bb[0] + 1) * (bb[3] - bb[2] + 1) >= SPAN_MIN_AREA]
    if large:  # their coverage goes by row spans: all in one batch
        _compute_spans(forms, large, np.array([layers[i].src.size for i in large], np.float64))
    # nearest first: far layers hidden behind drawn ones are then skipped after one comparison
    order = sorted((bb[4], i) for i, bb in enumerate(boxes) if bb is not None)
    for _, i in order:
        L = layers[i]
        x0, x1, y0, y1, _ = boxes[i]
        xs = np.arange(x0, x1 + 1, dtype=np.float32)[None, :]
        ys = np.arange(y0, y1 + 1, dtype=np.float32)[:, None]
        d = _affine(forms.D[i], xs, ys)
        dsl = disp[y0:y1 + 1, x0:x1 + 1]
        nearer = d > dsl
        if not nearer.any():
            continue
        cov = _coverage(L, forms, i, xs, ys, d) & nearer
        np.copyto(dsl, d, where=cov)
        np.copyto(ids[y0:y1 + 1, x0:x1 + 1], i, where=cov)
    return disp, ids, boxes


def _remap_flat(image: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """cv2.remap at N scattered points (maps reshaped to rows of 1024: remap wants 2D maps)."""
    m = mx.size
    cols = 1024 if m > 1024 else max(m, 1)
    rows = -(-m // cols)
    pad = rows * cols - m
    if pad:
        mx, my = np.pad(mx, (0, pad)), np.pad(my, (0, pad))
    r = cv2.remap(image, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return r.reshape(rows * cols, -1)[:m]


CHUNK = 1 << 15  # pixels per shading chunk: temporaries stay in cache


def _shade_view(layers: list[_Layer], forms: _ViewForms, ids: np.ndarray, rig: StereoRig,
                world: World, R_cw: np.ndarray, atlas: TextureAtlas, lod_bias: float) -> np.ndarray:
    """Radiance (HxWx3 float32) of one view from its z-buffer (layer ids)."""
    H, W = ids.shape
    f, cx, cy = rig.fx, rig.cx, rig.cy
    flat = ids.ravel()
    planes = [np.empty(H * W, np.float32) for _ in range(3)]  # planar channels: fast 1-D ops

    # sky: colour by elevation of the ray in the world, clouds by direction (identical in both views)
    sky = np.flatnonzero(flat < 0)
    if sky.size:
        px = (sky % W).astype(np.float32)
        py = (sky // W).astype(np.float32)
        r = np.stack([(px - cx) / f, (py - cy) / f, np.ones_like(px)], axis=1) @ R_cw.T.astype(np.float32)
        col = _sky_colour(r, world, atlas, f, lod_bias)
        for k in range(3):
            planes[k][sky] = col[:, k]
    if layers:
        _shade_surfaces(layers, forms, ids, planes, rig, atlas, lod_bias)
        _reflect(layers, ids, planes, rig, world, R_cw, atlas, lod_bias)
    return cv2.merge([p.reshape(H, W) for p in planes])


GROUND_SHADE = 0.3  # brightness of the ground that a reflected ray pointing down meets


def _sky_colour(r: np.ndarray, world: World, atlas: TextureAtlas, f: float, lod_bias: float) -> np.ndarray:
    """Nx3 radiance (0..1) seen along world directions ``r`` (Nx3): the sky's gradient and clouds
    above the horizon, a grey ground below it."""
    horiz = np.sqrt(r[:, 0] ** 2 + r[:, 2] ** 2)
    elev = np.arctan2(-r[:, 1], horiz)
    az = np.arctan2(r[:, 0], r[:, 2])
    a = np.clip(elev / 0.5, 0.0, 1.0)[:, None] ** 0.6
    col = world.sky_horizon * (1 - a) + world.sky_top * a
    below = (elev < 0)[:, None]
    if world.clouds and world.cloud_amount > 0:
        sc = 600.0
        lod = np.full(r.shape[0], math.log2(max(sc / f, 1e-6)) + lod_bias, np.float32)
        ti = atlas.index[world.clouds]
        c = _sample_atlas(atlas, (az * sc).astype(np.float32), (elev * sc * 2.5).astype(np.float32), lod,
                          ti * atlas.max_levels, int(atlas.levels[ti]) - 1, atlas.width0[ti], atlas.height0[ti])
        c = (c[0] / np.float32(255.0))[:, None]
        ground = np.float32(GROUND_SHADE) * (np.float32(0.4) + c)  # a textured ground (reflections only)
        c = c * world.cloud_amount * np.clip(elev / 0.05, 0, 1)[:, None]
        col = np.where(below, ground, col * (1 - c) + np.float32(0.95) * c)
    else:
        col = np.where(below, np.float32(GROUND_SHADE), col)
    return (col * np.float32(min(1.2, float(world.light.mean())))).astype(np.float32)


def _reflect(layers: list[_Layer], ids: np.ndarray, planes: list[np.ndarray], rig: StereoRig, world: World,
             R_cw: np.ndarray, atlas: TextureAtlas, lod_bias: float) -> None:
    """Mix a mirror reflection of the sky and ground into glossy surfaces (``Surface.gloss``). The
    reflected direction depends on the pixel's ray, not on the camera's position, so a reflection
    shows at disparity 0 while its surface shows at the surface's disparity: the two views disagree
    there, as they do on real car paint and glass. The truth stays the surface's."""
    gloss = np.array([L.src.gloss for L in layers], np.float32)
    if not (gloss > 0).any():
        return
    flat = ids.ravel()
    P = np.flatnonzero(flat >= 0)
    P = P[gloss[flat[P]] > 0]  # every glossy pixel of the view, in one batch
    if not P.size:
        return
    lid = flat[P]
    X, Y = _pixel_coords(rig.width, rig.height)
    r = np.stack([(X.take(P) - rig.cx) / rig.fx, (Y.take(P) - rig.cy) / rig.fy, np.ones(P.size, np.float32)], 1)
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    n = np.stack([L.n for L in layers]).astype(np.float32)[lid]
    r -= 2 * (r * n).sum(1, keepdims=True) * n
    env = _sky_colour(r @ R_cw.T.astype(np.float32), world, atlas, rig.fx, lod_bias)
    g = gloss[lid]
    for k in range(3):
        planes[k][P] = planes[k][P] * (1 - g) + env[:, k] * g


@functools.lru_cache(maxsize=8)
def _pixel_coords(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat float32 x and y of every pixel (row-major), to gather instead of dividing."""
    y, x = np.divmod(np.arange(width * height), width)
    return x.astype(np.float32), y.astype(np.float32)


SMALL_LAYER = 4096  # pixels: smaller layers are shaded together in one gathered batch


def _texels(P: np.ndarray, x: np.ndarray, y: np.ndarray, c: dict, atlas: TextureAtlas, bias: np.float32) -> np.ndarray:
    """Texture colour (3 planar channels of N, 0..255) at pixels (x, y) of surfaces with constants ``c``: affine
    forms D, SD, TD (``(a, b, e)``: ``a*x + b*y + e``) and the texture's ``key0``, ``lmax``, ``w0``,
    ``h0`` (see ``_sample_atlas``). Every constant is a scalar (one surface) or an array aligned
    with the pixels (many surfaces at once): the same formulas either way."""
    (D0, D1, D2), (S0, S1, S2), (T0, T1, T2) = c["D"], c["SD"], c["TD"]
    d = D0 * x + D1 * y + D2
    inv = np.float32(1.0) / d
    s = (S0 * x + S1 * y + S2) * inv
    t = (T0 * x + T1 * y + T2) * inv
    # texel footprint from the quotient rule: ds/dx = (S_x - s D_x) / d, ...
    sx, sy = S0 - s * D0, S1 - s * D1
    tx, ty = T0 - t * D0, T1 - t * D1
    rho2 = np.maximum(sx * sx + tx * tx, sy * sy + ty * ty) * (inv * inv)
    lod = np.float32(0.5) * np.log2(np.maximum(rho2, np.float32(1e-12))) + bias
    return _sample_atlas(atlas, s, t, lod, c["key0"], c["lmax"], c["w0"], c["h0"])


def _sample_atlas(atlas: TextureAtlas, s: np.ndarray, t: np.ndarray, lod: np.ndarray, key0: Any, lmax: Any,
                  w0: Any, h0: Any) -> np.ndarray:
    """Trilinear samples (3 planar float32 channels, 0..255) at level-0 texel coordinates (s, t), mirrored
    repeat, mip level ``lod`` (fractional: the two nearest levels are blended). ``key0``: the
    texture's first index in the atlas' flat level tables, ``lmax``: its coarsest level,
    ``w0``/``h0``: its level-0 size (scalars, or arrays aligned with the samples). Sizes are
    powers of two, so mirroring once at level 0 is exact at every level: level l samples at
    (m + 1/2) / 2^l - 1/2."""
    half = np.float32(0.5)
    lod = np.clip(lod, np.float32(0.0), np.asarray(lmax).astype(np.float32))
    l0f = np.floor(lod)
    frac = lod - l0f  # float32 (exact): the blend below stays in float32
    l0 = l0f.astype(np.intp)
    l1 = np.minimum(l0 + 1, lmax)
    # mirrored repeat with period 2w: m -> w - 1/2 - |(m mod 2w) - (w - 1/2)|, plus the 1/2 of the
    # level mapping; np.mod on floats is ~20x slower than this floor form
    ms = s - np.floor(s * (half / w0)) * (2 * w0)
    ms = w0 - np.abs(ms - (w0 - half))
    mt = t - np.floor(t * (half / h0)) * (2 * h0)
    mt = h0 - np.abs(mt - (h0 - half))
    k0 = key0 + l0
    sc0 = atlas.scales.take(l0)
    a = _remap_flat(atlas.image, ms * sc0 + atlas.x0m.take(k0), mt * sc0 + atlas.y0m.take(k0))
    ca = [a[:, k].astype(np.float32) for k in range(3)]
    if not frac.any():  # magnified or at the coarsest level everywhere: one level is exact
        return ca
    k1 = key0 + l1
    sc1 = atlas.scales.take(l1)
    b = _remap_flat(atlas.image, ms * sc1 + atlas.x0m.take(k1), mt * sc1 + atlas.y0m.take(k1))
    out = []
    for k, c in enumerate(ca):  # c + (b - c) * frac
        db = b[:, k].astype(np.float32)
        db -= c
        blend = db * frac
        blend += c
        out.append(blend)
    return out


def _shade_surfaces(layers: list[_Layer], forms: _ViewForms, ids: np.ndarray, planes: list[np.ndarray],
                    rig: StereoRig, atlas: TextureAtlas, lod_bias: float) -> None:
    """Shade every surface pixel of one view into ``planes`` (3 flat float32 channels): big surfaces one
    by one over their own pixels (one stable sort of the layer ids lists them all; constants stay scalars), small
    ones together in one batch (constants gathered per pixel), which saves the per-surface call
    overhead."""
    W = rig.width
    X, Y = _pixel_coords(W, rig.height)
    n = len(layers)
    flat = ids.ravel()
    key = flat + 1  # 0 = sky, 1 + i = layer i
    counts = np.bincount(key, minlength=n + 1)
    # every layer's pixels in row-major order (texture access stays coherent) from one stable sort
    by_layer = np.argsort(key.astype(np.uint16) if n < 65535 else key, kind="stable")
    start = np.cumsum(counts)
    counts, start = counts[1:], start[:-1]  # start[i]: first entry of layer i in by_layer
    bias = np.float32(lod_bias)
    src = [L.src for L in layers]
    tex = np.array([atlas.index[s.texture] for s in src], np.intp)
    sat = np.array([s.saturation for s in src], np.float32)[:, None]
    colour = np.stack([s.colour for s in src]).astype(np.float32) / np.float32(255.0)
    satc, greyc = colour * sat, colour * (np.float32(1.0) - sat)
    satc_t, greyc_t = np.ascontiguousarray(satc.T), np.ascontiguousarray(greyc.T)  # (3, L): per-channel gathers
    f32 = forms.D.astype(np.float32), forms.SD.astype(np.float32), forms.TD.astype(np.float32)
    lmax = (atlas.levels.take(tex) - 1).astype(np.intp)
    w0, h0, key0 = atlas.width0.take(tex), atlas.height0.take(tex), tex * atlas.max_levels

    def finish(P: np.ndarray, col: list[np.ndarray], sc: Any, gc: Any) -> None:
        # colour * (grey + sat (c - grey)) = c * (sat colour) + grey * ((1 - sat) colour)
        gray = col[0] + col[1]
        gray += col[2]
        gray *= np.float32(1.0 / 3.0)
        for k in range(3):
            v = col[k] * sc[k]
            v += gray * gc[k]
            planes[k][P] = v

    is_small = (counts < SMALL_LAYER) & np.array([s.decal is None for s in src])
    for i in range(n):
        if counts[i] == 0 or is_small[i]:
            continue
        order = by_layer[start[i]:start[i] + counts[i]]
        c = {"D": f32[0][i], "SD": f32[1][i], "TD": f32[2][i], "lmax": lmax[i], "w0": w0[i], "h0": h0[i],
             "key0": key0[i]}
        for c0 in range(0, order.size, CHUNK):
            P = order[c0:c0 + CHUNK]
            x, y = X.take(P), Y.take(P)
            col = _texels(P, x, y, c, atlas, bias)
            if src[i].decal == "road":
                col = _road_decal(col, forms, i, x, y, layers[i].decal_params)
            finish(P, col, satc[i], greyc[i])
    if (is_small & (counts > 0)).any():
        P_all = np.concatenate([by_layer[start[i]:start[i] + counts[i]] for i in np.flatnonzero(is_small & (counts > 0))])
        for c0 in range(0, P_all.size, CHUNK):
            P = P_all[c0:c0 + CHUNK]
            lid = flat[P].astype(np.intp)
            x, y = X.take(P), Y.take(P)
            c = {"D": tuple(f32[0][:, j].take(lid) for j in range(3)), "SD": tuple(f32[1][:, j].take(lid) for j in range(3)),
                 "TD": tuple(f32[2][:, j].take(lid) for j in range(3)), "lmax": lmax.take(lid), "w0": w0.take(lid),
                 "h0": h0.take(lid), "key0": key0.take(lid)}
            finish(P, _texels(P, x, y, c, atlas, bias), satc_t[:, lid], greyc_t[:, lid])


def _road_decal(col: np.ndarray, forms: _ViewForms, i: int, x: np.ndarray, y: np.ndarray, p: dict) -> np.ndarray:
    """Lane markings and car shadows painted on the road (u lateral from its left edge, v along
    it, metres), anti-aliased by the pixel footprint. ``col``: 3 planar channels in 0..255."""
    d = _affine(forms.D[i], x, y)
    u = _affine(forms.UD[i], x, y) / d
    v = _affine(forms.VD[i], x, y) / d
    # metres per pixel across (u) and along (v) the road, quotient rule as for texels
    D, UD, VD = forms.D[i], forms.UD[i], forms.VD[i]
    fu = np.maximum(np.abs(np.float32(UD[0]) - u * np.float32(D[0])), np.abs(np.float32(UD[1]) - u * np.float32(D[1]))) / d
    fv = np.maximum(np.abs(np.float32(VD[0]) - v * np.float32(D[0])), np.abs(np.float32(VD[1]) - v * np.float32(D[1]))) / d
    fu, fv = np.maximum(fu, 1e-4), np.maximum(fv, 1e-4)
    rh, period, duty = p["rh"], p["period"], p["duty"]
    if p.get("shadow_map") is not None:
        m, v_lo, res = p["shadow_map"]
        mult = _remap_flat(m, (u / np.float32(res)).astype(np.float32),
                           ((v - np.float32(v_lo)) / np.float32(res)).astype(np.float32))
        mult = mult.reshape(-1)
        col = [c * mult for c in col]
    if not p["edges"]:
        return col
    width = np.float32(0.12)
    alpha = np.zeros_like(u)
    for c in (0.35, 2 * rh - 0.35):
        alpha = np.maximum(alpha, np.clip((width - np.abs(u - c)) / fu + 0.5, 0, 1))
    if p["lanes"]:
        dash = np.clip((duty * period - (v - np.floor(v / period) * period)) / fv + 0.5, 0, 1)
        for c in p["lanes"]:
            alpha = np.maximum(alpha, np.clip((width - np.abs(u - c)) / fu + 0.5, 0, 1) * dash)
    a = alpha * np.float32(0.85)
    return [c + (np.float32(0.85 * 255.0) - c) * a for c in col]


def _occlusion(layers: list[_Layer], forms_r: _ViewForms, boxes_right: list, disp_left: np.ndarray,
               rig: StereoRig, rows: tuple[int, int] | None = None) -> np.ndarray:
    """Left pixels whose 3D point is hidden from the right camera (a nearer surface covers the
    continuous right coordinate x - d) or whose x - d is outside [0, width - 1].
    ``rows``: only this band of rows [r0, r1) (the result covers the band)."""
    H, W = disp_left.shape
    r0, r1 = rows if rows is not None else (0, H)
    dl = disp_left[r0:r1]
    fB = rig.fx * rig.baseline
    xr = np.arange(W, dtype=np.float32)[None, :] - dl
    occ = (xr < 0) | (xr > W - 1)
    thr = dl * np.float32(1 + 1e-4) + np.float32(1e-3)  # same surface: equal up to rounding
    for i, (L, bb) in enumerate(zip(layers, boxes_right)):
        if bb is None:
            continue
        x0, x1, y0, y1, zmin = bb
        y0, y1 = max(y0, r0), min(y1, r1 - 1)
        if y0 > y1:
            continue
        rs = slice(y0 - r0, y1 - r0 + 1)
        dmax = fB / zmin  # a point this layer hides has a smaller disparity, so x < x_r + dmax
        xa, xb = x0, min(W - 1, x1 + int(math.ceil(dmax)) + 1)
        cols = slice(xa, xb + 1)
        sub = xr[rs, cols]
        ys = np.arange(y0, y1 + 1, dtype=np.float32)[:, None]
        d = _affine(forms_r.D[i], sub, ys)
        cand = d > thr[rs, cols]
        if not cand.any():
            continue
        hidden = _coverage(L, forms_r, i, sub, ys, d) & cand
        occ[rs, cols] |= hidden
    return occ


SHADOW_RES = 0.08  # metres per texel of the road's shadow map


def _shadow_map(p: dict, time_s: float) -> tuple[np.ndarray, float, float]:
    """Car shadows on the road at time ``time_s`` as a brightness multiplier map over road (u, v)
    (filled rectangles, blurred for soft edges): (map, v_start, resolution)."""
    sh = [(u + vu * time_s - p["u0"], v + vv * time_s - p["v0"], hw, hl, yaw, k)
          for u, v, hw, hl, yaw, vu, vv, k in p["shadows"]]
    v_lo = max(0.0, min(v for _, v, *_ in sh) - 8.0)
    v_hi = max(v for _, v, *_ in sh) + 8.0
    w = int(math.ceil(2 * p["rh"] / SHADOW_RES)) + 2
    h = int(math.ceil((v_hi - v_lo) / SHADOW_RES)) + 2
    dark = np.zeros((h, w), np.float32)
    for u, v, hw, hl, yaw, k in sh:
        c, s_ = math.cos(yaw), math.sin(yaw)
        ex, ez = np.array([c, -s_]), np.array([s_, c])  # car axes in (u, v)
        corners = [np.array([u, v]) + a * hw * ex + b * hl * ez for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        pts = np.array([[(q[0]) / SHADOW_RES, (q[1] - v_lo) / SHADOW_RES] for q in corners])
        cv2.fillConvexPoly(dark, np.round(pts * 16).astype(np.int32), float(k), lineType=cv2.LINE_AA, shift=4)
    dark = cv2.GaussianBlur(dark, (0, 0), 0.3 / SHADOW_RES)
    return np.ascontiguousarray(1.0 - np.clip(dark, 0, 0.95), dtype=np.float32), v_lo, SHADOW_RES


def _to_camera(world: World, R_wc: np.ndarray, C: np.ndarray, time_s: float) -> list[_Layer]:
    layers = []
    for s in world.surfaces:
        O = s.origin + s.velocity * time_s
        params = s.decal_params
        if s.decal == "road" and params.get("shadows"):
            params = dict(params, shadow_map=_shadow_map(params, time_s))
        layers.append(_Layer(s, R_wc @ (O - C), R_wc @ s.u_axis, R_wc @ s.v_axis, R_wc @ s.normal, params))
    return layers


def _cull(layers: list[_Layer], baseline: float) -> list[_Layer]:
    """Drop closed faces whose back both cameras see (exact: a closed solid's front faces hide them)."""
    out = []
    for L in layers:
        if L.src.closed:
            a = float(L.n @ (np.zeros(3) - L.O))
            b = float(L.n @ (np.array([baseline, 0.0, 0.0]) - L.O))
            if a <= 0 and b <= 0:
                continue
        out.append(L)
    return out


@dataclasses.dataclass
class CameraResponse:
    """One camera's photometric response: exposure, per-channel gain, vignetting strength
    (brightness lost at the corner), blur sigma (px at full resolution), noise sigma (8-bit
    levels), gamma."""

    exposure: float
    gain: np.ndarray
    vignetting: float
    blur: float
    noise: float
    gamma: float
    gain_map: Any = None  # cached (rig key, HxWx3 map)


@functools.lru_cache(maxsize=1)
def _noise_pool(n: int = 1 << 22) -> np.ndarray:
    """A fixed pool of standard normal samples; each view takes a random window of it (far
    cheaper than drawing fresh samples, and i.i.d. within an image)."""
    return np.random.default_rng(20240613).standard_normal(n, dtype=np.float32)


@functools.lru_cache(maxsize=8)
def _radius2(width: int, height: int, cx: float, cy: float) -> np.ndarray:
    """Squared distance from the principal point over the squared corner distance (HxW)."""
    xs = (np.arange(width, dtype=np.float32) - np.float32(cx)) / np.float32(width / 2)
    ys = (np.arange(height, dtype=np.float32) - np.float32(cy)) / np.float32(width / 2)
    r2 = (ys[:, None] ** 2 + xs[None, :] ** 2) / np.float32(1.0 + (height / width) ** 2)
    r2.setflags(write=False)
    return r2


def _gain_map(cam: CameraResponse, rig: StereoRig) -> np.ndarray:
    """255 * exposure * per-channel gain * vignetting (1 - v r^2 / r_corner^2), HxWx3 float32."""
    key = (rig.width, rig.height, rig.cx, rig.cy)
    if cam.gain_map is None or cam.gain_map[0] != key:
        vig = cv2.addWeighted(_radius2(*key), -float(cam.vignetting), _radius2(*key), 0.0, 1.0)  # 1 - v r2
        gain = (255.0 * cam.exposure * cam.gain.astype(np.float64)).tolist()
        m = cv2.merge([vig * np.float32(g) for g in gain])
        cam.gain_map = (key, m)
    return cam.gain_map[1]


def expose(img: np.ndarray, cam: CameraResponse, rig: StereoRig, rng: np.random.Generator, scale: float) -> np.ndarray:
    """Camera model: exposure, per-channel gain and vignetting, blur, noise (8-bit levels),
    quantisation, then the response curve (gamma, as a lookup table on the 8-bit values)."""
    out = cv2.multiply(img, _gain_map(cam, rig))
    sigma = cam.blur * scale
    if sigma > 0.05:
        out = cv2.GaussianBlur(out, (0, 0), sigma)
    if cam.noise > 0:
        pool, m = _noise_pool(), out.size
        if m < pool.size:
            off = int(rng.integers(0, pool.size - m))
            noise = pool[off:off + m].reshape(out.shape)
        else:
            noise = rng.standard_normal(out.shape, dtype=np.float32)
        out = cv2.scaleAdd(noise, float(cam.noise), out)
    u8 = cv2.convertScaleAbs(cv2.max(out, 0.0))  # rounds and saturates to [0, 255]
    if abs(cam.gamma - 1.0) > 1e-3:
        lut = np.clip(np.round(255.0 * (np.arange(256) / 255.0) ** cam.gamma), 0, 255).astype(np.uint8)
        u8 = cv2.LUT(u8, lut)
    return u8


def rotation_cw(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-world rotation: yaw about y, then pitch about x, then roll about z (radians)."""
    cy_, sy_ = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    Ry = np.array([[cy_, 0, sy_], [0, 1, 0], [-sy_, 0, cy_]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Ry @ Rx @ Rz


_POOL: tuple[int, Any] | None = None


def _pool() -> Any:
    """A one-worker thread pool of this process (re-created after a fork)."""
    global _POOL
    import os
    from concurrent.futures import ThreadPoolExecutor

    if _POOL is None or _POOL[0] != os.getpid():
        _POOL = (os.getpid(), ThreadPoolExecutor(max_workers=1, thread_name_prefix="synthetic-view"))
    return _POOL[1]


def render_views(world: World, rig: StereoRig, R_cw: np.ndarray, C: np.ndarray, time_s: float, bank: TextureBank,
                 lod_bias: float, post: Sequence[Any] | None = None, threads: int = 2):
    """Both views (z-buffer, shading, optional per-view ``post`` on the radiance), the left one on
    a worker thread when ``threads`` > 1 (numpy and OpenCV release the GIL), then the occlusion."""
    B = rig.baseline
    layers = _cull(_to_camera(world, R_cw.T, C, time_s), B)
    atlas = bank.atlas

    def view(cam_x: float, k: int):
        forms = _view_forms(layers, cam_x, rig)
        d, ids, boxes = _zbuffer(layers, forms, cam_x, rig)
        img = _shade_view(layers, forms, ids, rig, world, R_cw, atlas, lod_bias)
        if post is not None:
            img = post[k](img)
        return d, img, forms, boxes

    if threads > 1:
        fut = _pool().submit(view, 0.0, 0)
        dr, ir, forms_r, boxes_r = view(B, 1)
        dl, il, _, _ = fut.result()
    else:
        dl, il, _, _ = view(0.0, 0)
        dr, ir, forms_r, boxes_r = view(B, 1)
    if threads > 1:  # two bands of rows in parallel
        mid = rig.height // 2
        fut = _pool().submit(_occlusion, layers, forms_r, boxes_r, dl, rig, (0, mid))
        low = _occlusion(layers, forms_r, boxes_r, dl, rig, (mid, rig.height))
        occ = np.concatenate([fut.result(), low], axis=0)
    else:
        occ = _occlusion(layers, forms_r, boxes_r, dl, rig)
    return il, ir, dl, dr, occ


def render_surfaces(world: World | Sequence[Surface], rig: StereoRig, R_cw: np.ndarray | None = None,
                    C: np.ndarray | None = None, time_s: float = 0.0, bank: TextureBank | None = None,
                    lod_bias: float = 0.5, threads: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Render surfaces (world coordinates) from a left camera at ``C`` with orientation ``R_cw``.

    Returns (radiance_left, radiance_right, disp_left, disp_right, occ_left): radiance is HxWx3
    float32 before the camera model. Used by ``render_pair``/``render_drive`` and by tests.
    """
    if not isinstance(world, World):
        world = World(list(world), np.array([0.4, 0.6, 0.9], np.float32), np.array([0.8, 0.85, 0.9], np.float32),
                      "", 0.0, np.ones(3, np.float32))
    bank = bank or texture_bank(256)
    R_cw = np.eye(3) if R_cw is None else np.asarray(R_cw, np.float64)
    C = np.zeros(3) if C is None else np.asarray(C, np.float64)
    return render_views(world, rig, R_cw, C, time_s, bank, lod_bias, None, threads)

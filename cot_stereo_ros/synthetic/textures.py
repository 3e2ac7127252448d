"""Texture bank for the synthetic scenes: procedural textures plus photographs shipped in packages.

Every texture is made as an ``HxWx3 float32`` image in [0, 1] (power-of-two sizes) with a mip
pyramid (``cv2.pyrDown``), kept as 8-bit levels and packed into one atlas, so the renderer can
sample it at the right level of detail (no aliasing on distant surfaces, which
would make the two views disagree beyond the noise level). The photographs are the natural
images that scikit-image and matplotlib install with themselves (no downloads); a missing one is
skipped. The bank is built once per process and size, deterministically.
"""
from __future__ import annotations

import functools
import importlib.util
import math
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from cot_stereo_ros.config import ConfigError
from cot_stereo_ros.datasets.readers import IMAGE_SUFFIXES, DatasetError, read_image

# Natural photographs found inside installed packages: (package, relative path).
# skimage's motorcycle stereo pair is deliberately absent: it is a real stereo benchmark scene.
PHOTOS: dict[str, tuple[str, str]] = {
    "astronaut": ("skimage", "data/astronaut.png"),
    "chelsea": ("skimage", "data/chelsea.png"),
    "coffee": ("skimage", "data/coffee.png"),
    "rocket": ("skimage", "data/rocket.jpg"),
    "hubble": ("skimage", "data/hubble_deep_field.jpg"),
    "camera": ("skimage", "data/camera.png"),
    "brick": ("skimage", "data/brick.png"),
    "grass": ("skimage", "data/grass.png"),
    "gravel": ("skimage", "data/gravel.png"),
    "moon": ("skimage", "data/moon.png"),
    "coins": ("skimage", "data/coins.png"),
    "text": ("skimage", "data/text.png"),
    "page": ("skimage", "data/page.png"),
    "color": ("skimage", "data/color.png"),
    "ihc": ("skimage", "data/ihc.png"),
    "grace_hopper": ("matplotlib", "mpl-data/sample_data/grace_hopper.jpg"),
}

PROCEDURAL = ("noise", "asphalt", "bricks", "stripes", "facade", "tiles", "foliage", "flat",
              "paint", "glass", "checker", "clouds", "pavement")
VARIANTS = 3  # procedural variants per kind (fixed seeds)


def _package_dir(name: str) -> Path | None:
    spec = importlib.util.find_spec(name)
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(list(spec.submodule_search_locations)[0])


def load_photo(name: str) -> np.ndarray | None:
    """A shipped photograph as float32 RGB in [0, 1], or None when its package is not installed."""
    pkg, rel = PHOTOS[name]
    root = _package_dir(pkg)
    if root is None or not (root / rel).is_file():
        return None
    try:  # Pillow (a matplotlib dependency) reads them without libpng's iCCP warnings
        from PIL import Image

        with Image.open(root / rel) as im:
            img = np.asarray(im.convert("RGB"))
    except Exception:
        img = cv2.imread(str(root / rel), cv2.IMREAD_COLOR)
        if img is None:
            return None
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img.astype(np.float32) / 255.0


def _fractal(rng: np.random.Generator, size: int, octaves: int = 6, base: int = 4, persistence: float = 0.55,
             channels: int = 1) -> np.ndarray:
    """Multi-octave value noise in roughly [0, 1] (upsampled random grids, bicubic)."""
    out = np.zeros((size, size, channels), np.float32)
    amp, total = 1.0, 0.0
    cells = base
    for _ in range(octaves):
        grid = rng.random((cells, cells, channels), dtype=np.float32)
        up = cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        out += amp * up.reshape(size, size, channels)
        total += amp
        amp *= persistence
        cells = min(cells * 2, size)
    out /= total
    out = (out - out.mean()) / (out.std() + 1e-6)
    return np.clip(0.5 + 0.18 * out, 0.0, 1.0)


def _colour(rng: np.random.Generator, lo: float = 0.15, hi: float = 0.85) -> np.ndarray:
    """A muted random colour (real street scenes are far less saturated than uniform RGB)."""
    c = rng.uniform(lo, hi, 3)
    g = c.mean()
    return (g + rng.uniform(0.25, 0.7) * (c - g)).astype(np.float32)


def procedural(kind: str, rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """One procedural texture of ``kind`` (see PROCEDURAL) as float32 RGB in [0, 1], size x size
    (``size`` a power of two, so that every mip level exactly halves)."""
    s = size
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32)
    if kind == "noise":
        n = _fractal(rng, s, channels=3, persistence=rng.uniform(0.45, 0.7))
        tex = 0.3 * n + 0.7 * n.mean(axis=2, keepdims=True) * _colour(rng, 0.4, 1.2)
    elif kind == "asphalt":  # fine aggregate grain, mid-scale wear, darker repaired patches
        grain = cv2.GaussianBlur(rng.random((s, s), dtype=np.float32), (0, 0), 0.6)
        grain = (grain - grain.mean()) / (grain.std() + 1e-6)
        wear = _fractal(rng, s, octaves=5, base=4, persistence=0.6)[..., 0] - 0.5
        stones = (rng.random((s, s), dtype=np.float32) < 0.02) * rng.uniform(0.1, 0.3, (s, s)).astype(np.float32)
        grey = rng.uniform(0.28, 0.45)
        v = grey + 0.09 * grain + 0.1 * wear + stones
        patch = _fractal(rng, s, octaves=2, base=2)[..., 0] > 0.64
        v = np.where(patch, v * rng.uniform(0.7, 0.85), v)
        tex = v[..., None] * np.array([1.0, 1.0, rng.uniform(0.97, 1.06)], np.float32)
    elif kind in ("bricks", "pavement"):
        bh = int(rng.integers(10, 24)) if kind == "bricks" else int(rng.integers(20, 40))
        bw = bh * (2 if kind == "bricks" else 1)
        mortar = max(1, bh // 8)
        row = (yy // bh).astype(np.int64)
        shift = np.where(row % 2 == 1, bw // 2, 0)
        col = ((xx + shift) // bw).astype(np.int64)
        base = _colour(rng, 0.3, 0.75) if kind == "bricks" else np.full(3, rng.uniform(0.4, 0.7), np.float32)
        per = rng.uniform(0.8, 1.2, (int(row.max()) + 2, int(col.max()) + 2)).astype(np.float32)
        tex = base * per[row, col][..., None]
        is_mortar = ((yy % bh) < mortar) | (((xx + shift) % bw) < mortar)
        tex[is_mortar] = rng.uniform(0.55, 0.8)
        tex *= 0.85 + 0.3 * _fractal(rng, s, octaves=5, base=16)
    elif kind == "stripes":
        ang = rng.uniform(0, np.pi)
        period = rng.uniform(4, 40)
        phase = (xx * np.cos(ang) + yy * np.sin(ang)) / period
        prof = (np.sin(2 * np.pi * phase) > rng.uniform(-0.5, 0.5)).astype(np.float32)
        c1, c2 = _colour(rng), _colour(rng)
        tex = c1 * prof[..., None] + c2 * (1 - prof[..., None])
        tex *= 0.9 + 0.2 * _fractal(rng, s, octaves=4, base=8)
    elif kind == "facade":
        wall = _colour(rng, 0.35, 0.8)
        tex = wall * (0.9 + 0.2 * _fractal(rng, s, octaves=5, base=8))
        cw, ch = int(rng.integers(24, 64)), int(rng.integers(28, 64))
        ww, wh = int(cw * rng.uniform(0.4, 0.75)), int(ch * rng.uniform(0.4, 0.7))
        win = ((xx % cw) < ww) & ((yy % ch) < wh)
        glass = _colour(rng, 0.05, 0.35) * (0.8 + 0.4 * _fractal(rng, s, octaves=3, base=4))
        tex = np.where(win[..., None], glass, tex)
        frame = win & (((xx % cw) < 2) | ((yy % ch) < 2) | ((xx % cw) >= ww - 2) | ((yy % ch) >= wh - 2))
        tex[frame] = rng.uniform(0.6, 0.95)
    elif kind == "tiles":
        t = int(rng.integers(16, 48))
        cell = ((xx // t) + (yy // t)).astype(np.int64) % 2
        c1, c2 = _colour(rng), _colour(rng)
        tex = np.where(cell[..., None] == 1, c1, c2) * (0.9 + 0.2 * _fractal(rng, s, octaves=4, base=16))
        grout = ((xx % t) < 2) | ((yy % t) < 2)
        tex[grout] = rng.uniform(0.3, 0.7)
    elif kind == "checker":
        t = int(rng.integers(4, 24))
        cell = ((xx // t) + (yy // t)).astype(np.int64) % 2
        tex = np.where(cell[..., None] == 1, _colour(rng), _colour(rng))
    elif kind == "foliage":
        n = _fractal(rng, s, octaves=7, base=8, persistence=0.75, channels=1)
        green = np.array([rng.uniform(0.15, 0.35), rng.uniform(0.3, 0.55), rng.uniform(0.08, 0.2)], np.float32)
        tex = green * (0.35 + 1.3 * n)
    elif kind == "flat":  # textureless
        tex = np.broadcast_to(_colour(rng, 0.1, 0.9), (s, s, 3)).copy()
    elif kind == "paint":  # almost textureless car paint / painted metal
        tex = _colour(rng, 0.05, 0.9) * (0.97 + 0.06 * _fractal(rng, s, octaves=3, base=2))
    elif kind == "glass":
        tex = np.float32(rng.uniform(0.05, 0.25)) * (0.8 + 0.4 * _fractal(rng, s, octaves=3, base=2))
        tex = np.repeat(tex, 3, axis=2) * np.array([0.9, 0.95, 1.05], np.float32)
    elif kind == "clouds":
        n = _fractal(rng, s, octaves=6, base=3, persistence=0.6)
        tex = np.repeat(np.clip((n - 0.45) * 2.5, 0, 1), 3, axis=2)
    else:
        raise ValueError(f"unknown procedural texture kind {kind!r} (known: {', '.join(PROCEDURAL)})")
    return np.clip(np.ascontiguousarray(tex, dtype=np.float32), 0.0, 1.0)


def mip_pyramid(tex: np.ndarray, min_size: int = 4) -> list[np.ndarray]:
    """Mip levels of a texture, finest first (each level is ``cv2.pyrDown`` of the previous)."""
    levels = [np.ascontiguousarray(tex, dtype=np.float32)]
    while min(levels[-1].shape[:2]) >= 2 * min_size:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def _quantise(levels: list[np.ndarray]) -> list[np.ndarray]:
    """8-bit copies of float mip levels (what the atlas samples; a quarter of the memory)."""
    return [np.clip(lv * 255.0 + 0.5, 0, 255).astype(np.uint8) for lv in levels]


def photo_crops(folder: str | Path, size: int) -> dict[str, np.ndarray]:
    """Square crops of the photographs in ``folder`` (sorted; spread along each image's long side,
    as many as it holds side by side), resized to ``size`` x ``size`` float32 RGB: more real
    texture for the scenes than the package photographs (e.g. the frames of a recorded drive;
    never a benchmark's images). Named ``<folder name>/<file stem>#<crop>``. ConfigError if the
    folder holds no readable image."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"photo folder {folder}: no such directory")
    out: dict[str, np.ndarray] = {}
    for path in sorted(q for q in folder.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES):
        try:
            img = read_image(path)
        except DatasetError:
            continue
        if min(img.shape[:2]) < 8:
            continue
        img = img.astype(np.float32) / 255.0
        h, w = img.shape[:2]
        side = min(h, w)
        n = max(1, int(round(max(h, w) / side)))
        for k in range(n):
            o = 0 if n == 1 else int(round(k * (max(h, w) - side) / (n - 1)))
            crop = img[o:o + side, :side] if h > w else img[:side, o:o + side]
            interp = cv2.INTER_AREA if side > size else cv2.INTER_CUBIC
            out[f"{folder.name}/{path.stem}#{k}"] = np.clip(cv2.resize(crop, (size, size), interpolation=interp), 0, 1)
    if not out:
        raise ConfigError(f"photo folder {folder}: no readable image ({', '.join(IMAGE_SUFFIXES)})")
    return out


class TextureBank:
    """Named mip-mapped textures (uint8 RGB levels): ``proc:<kind>:<i>`` and ``photo:<name>``
    (the package photographs, and square crops of the images in ``photo_dirs``)."""

    def __init__(self, size: int = 256, photo_dirs: Sequence[str | Path] = ()) -> None:
        if size < 8 or size & (size - 1):
            raise ValueError(f"texture size must be a power of two >= 8, got {size}")
        self.size = size
        self.levels: dict[str, list[np.ndarray]] = {}
        for k, kind in enumerate(PROCEDURAL):
            for i in range(VARIANTS):
                rng = np.random.default_rng([1234, k, i])
                self.levels[f"proc:{kind}:{i}"] = _quantise(mip_pyramid(procedural(kind, rng, size)))
        for name in PHOTOS:
            img = load_photo(name)
            if img is None:
                continue
            h, w = img.shape[:2]
            # power-of-two sizes (every mip level exactly halves), up to twice the tile size:
            # photos keep more detail than procedural tiles
            scale = min(1.0, 2 * size / max(h, w))
            pw = [int(2 ** round(math.log2(max(8.0, v * scale)))) for v in (w, h)]
            interp = cv2.INTER_AREA if pw[0] * pw[1] < w * h else cv2.INTER_CUBIC
            img = np.clip(cv2.resize(img, (pw[0], pw[1]), interpolation=interp), 0.0, 1.0)
            self.levels[f"photo:{name}"] = _quantise(mip_pyramid(img))
        for folder in photo_dirs:
            for name, img in photo_crops(folder, size).items():
                self.levels[f"photo:{name}"] = _quantise(mip_pyramid(img))
        self.names = sorted(self.levels)

    @functools.cached_property
    def atlas(self) -> "TextureAtlas":
        """All of the bank's textures packed into one image for the renderer, packed on first use."""
        return TextureAtlas(self)

    def matching(self, pattern: str) -> list[str]:
        """Texture names for a pattern: ``photo`` (any photo), ``proc:<kind>`` or an exact name."""
        if pattern == "photo":
            return [n for n in self.names if n.startswith("photo:")]
        if pattern in self.levels:
            return [pattern]
        return [n for n in self.names if n.startswith(pattern + ":")]


def texture_bank(size: int = 256, photo_dirs: Sequence[str | Path] = ()) -> TextureBank:
    """The process-wide texture bank for a tile size and photo folders (built once, deterministic)."""
    return _cached_bank(int(size), tuple(str(Path(d)) for d in photo_dirs))


@functools.lru_cache(maxsize=4)
def _cached_bank(size: int, photo_dirs: tuple[str, ...]) -> TextureBank:
    return TextureBank(size, photo_dirs)


class TextureAtlas:
    """All mip levels of a bank packed into one uint8 RGBx image, so one ``cv2.remap`` samples
    every surface of a view. Each tile has a 2-pixel reflected border, matching the mirrored-repeat
    coordinates the renderer computes (bilinear taps at a tile edge read the reflection)."""

    PAD = 2

    def __init__(self, bank: TextureBank, width: int = 4096) -> None:
        self.names = list(bank.names)
        self.index = {n: i for i, n in enumerate(self.names)}
        self.max_levels = max(len(bank.levels[n]) for n in self.names)
        tiles = [(ti, li, lv) for ti, n in enumerate(self.names) for li, lv in enumerate(bank.levels[n])]
        tiles.sort(key=lambda t: -t[2].shape[0])
        p = self.PAD
        x = y = shelf = 0
        placed = []
        for ti, li, lv in tiles:  # shelf packing, tallest first
            h, w = lv.shape[0] + 2 * p, lv.shape[1] + 2 * p
            if x + w > width:
                x, y, shelf = 0, y + shelf, 0
            placed.append((ti, li, lv, x, y))
            x += w
            shelf = max(shelf, h)
        # 4 channels (RGB + unused): OpenCV's remap has a vectorised 4-channel path, ~3x faster
        self.image = np.zeros((y + shelf, width, 4), np.uint8)
        n_t = len(self.names)
        # per (texture, level): x0, y0 of the tile interior, width, height (levels past a
        # texture's last one repeat its coarsest)
        self.table = np.zeros((n_t, self.max_levels, 4), np.float32)
        self.levels = np.array([len(bank.levels[n]) for n in self.names], np.int32)
        for ti, li, lv, x0, y0 in placed:
            tile = cv2.copyMakeBorder(lv, p, p, p, p, cv2.BORDER_REFLECT)
            self.image[y0:y0 + tile.shape[0], x0:x0 + tile.shape[1], :3] = tile
            self.table[ti, li] = (x0 + p, y0 + p, lv.shape[1], lv.shape[0])
        for ti in range(n_t):
            self.table[ti, self.levels[ti]:] = self.table[ti, self.levels[ti] - 1]
        self.scales = np.exp2(-np.arange(self.max_levels, dtype=np.float32))
        # flat per (texture * max_levels + level): tile origin minus 1/2 texel, for the sampler
        self.x0m = (self.table[..., 0] - 0.5).reshape(-1).astype(np.float32)
        self.y0m = (self.table[..., 1] - 0.5).reshape(-1).astype(np.float32)
        self.width0 = self.table[:, 0, 2].copy()
        self.height0 = self.table[:, 0, 3].copy()

"""Readers of stereo dataset folders, with their ground truth where the folder has it.

Layouts (``detect_layout`` finds which; ``open_folder`` reads it):

- ``kitti2015``: ``[training/]image_2``, ``image_3`` (``*_10.png``), ``disp_occ_0`` / ``disp_noc_0``
  (uint16 PNG, disparity * 256, 0 = invalid).
- ``kitti2012``: ``[training/]colored_0``, ``colored_1`` (or grey ``image_0``, ``image_1``),
  ``disp_occ`` / ``disp_noc``.
- ``middlebury``: scene folders (or one) with ``im0.png``, ``im1.png`` and ``disp0GT.pfm`` (MiddEval3)
  or ``disp0.pfm`` (2014/2021; inf = invalid), ``mask0nocc.png`` (255 = non-occluded, 128 =
  occluded) when present; and the older PNG layouts, whose disparity PNGs are scaled integers
  (0 = unknown): ``view1/view5 + disp1`` (2005/2006; ThirdSize x3, HalfSize x2, FullSize x1, from
  the image width), ``im2/im6 + disp2`` (2003 PNG: x4 at quarter size, from the width; 2001 PGM x8),
  ``scene1.row3.col3/col4 + truedisp.row3.col3.pgm`` (Tsukuba, x16).
- ``sceneflow``: ``frames_cleanpass`` or ``frames_finalpass`` ``/.../left|right/*.png`` with
  ``disparity/.../left/*.pfm``.
- ``pairs``: rectified pairs without ground truth, ``left/`` and ``right/`` image folders (PNG,
  JPEG, ...), paired by file name: what a user without a bag adapts on.
- ``synthetic``: ours (``save_synthetic_folder``): ``synthetic.json``, ``left/``, ``right/``
  (PNG), ``disp_left/``, ``disp_right/`` (PFM), ``occ_left/`` (PNG, 255 = occluded).

KITTI and the PNG Middlebury layouts mark unknown truth with 0; ``valid`` says where it is known.
``occ`` is the true occlusion where the layout gives it (KITTI: in disp_occ but not disp_noc).
"""
from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from typing import Any, Iterable, Sequence

import cv2
import numpy as np

from cot_stereo_ros.fileio import atomic_write

LAYOUTS = ("synthetic", "kitti2015", "kitti2012", "sceneflow", "middlebury", "pairs")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")


class DatasetError(ValueError):
    """A dataset folder that cannot be read: missing, unknown layout, or a broken file."""


# --------------------------------------------------------------------------------------------
# File formats
# --------------------------------------------------------------------------------------------
def read_pfm(path: str | Path) -> np.ndarray:
    """A PFM image (``Pf`` grey or ``PF`` colour) as float32, top row first (PFM stores bottom-up)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            header = f.readline().strip()
            if header not in (b"PF", b"Pf"):
                raise DatasetError(f"{path}: not a PFM file (header {header[:8]!r})")
            dims = f.readline()
            while dims.startswith(b"#"):
                dims = f.readline()
            m = re.match(rb"^\s*(\d+)\s+(\d+)\s*$", dims)
            if not m:
                raise DatasetError(f"{path}: bad PFM size line {dims[:40]!r}")
            w, h = int(m.group(1)), int(m.group(2))
            scale = float(f.readline().strip())
            channels = 3 if header == b"PF" else 1
            data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except ValueError as exc:
        if isinstance(exc, DatasetError):
            raise
        raise DatasetError(f"{path}: bad PFM header: {exc}") from None
    n = w * h * channels
    if data.size < n:
        raise DatasetError(f"{path}: PFM data truncated ({data.size} of {n} values)")
    img = data[:n].reshape(h, w, channels) if channels == 3 else data[:n].reshape(h, w)
    return np.ascontiguousarray(img[::-1]).astype(np.float32)


def write_pfm(path: str | Path, img: np.ndarray) -> None:
    """Write a float32 HxW (or HxWx3) array as little-endian PFM, atomically."""
    a = np.asarray(img, dtype=np.float32)
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise ValueError(f"PFM holds HxW or HxWx3 arrays, got shape {a.shape}")
    header = b"PF\n" if a.ndim == 3 else b"Pf\n"
    with atomic_write(path) as f:
        f.write(header + f"{a.shape[1]} {a.shape[0]}\n-1.0\n".encode())
        f.write(np.ascontiguousarray(a[::-1]).astype("<f4").tobytes())


def read_image(path: str | Path) -> np.ndarray:
    """An image file as HxWx3 uint8 RGB (grey is replicated, 16-bit reduced to 8)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{path}: cannot read image")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, axis=2)
    if img.shape[2] == 4:
        img = img[..., :3]
    return np.ascontiguousarray(img[..., ::-1])


def write_image(path: str | Path, rgb: np.ndarray) -> None:
    """Write an HxWx3 uint8 RGB (or HxW) image as PNG, atomically."""
    a = np.asarray(rgb)
    ok, buf = cv2.imencode(".png", a[..., ::-1] if a.ndim == 3 else a)
    if not ok:
        raise ValueError(f"cannot encode image of shape {a.shape} as PNG")
    with atomic_write(path) as f:
        f.write(buf.tobytes())


def read_kitti_disparity(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """KITTI disparity PNG (uint16, value = 256 * d, 0 = invalid) -> (disparity float32, valid)."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"{path}: cannot read disparity PNG")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise DatasetError(f"{path}: KITTI disparity must be a 16-bit single-channel PNG, got {raw.dtype} {raw.shape}")
    return raw.astype(np.float32) / 256.0, raw > 0


def write_kitti_disparity(path: str | Path, disp: np.ndarray, valid: np.ndarray | None = None) -> None:
    """Inverse of ``read_kitti_disparity`` (values clipped to the uint16 range; invalid -> 0)."""
    d = np.asarray(disp, np.float64)
    ok = np.isfinite(d) & (d > 0) if valid is None else np.asarray(valid, bool) & np.isfinite(d)
    raw = np.where(ok, np.clip(np.round(d * 256.0), 1, 65535), 0).astype(np.uint16)
    ok_, buf = cv2.imencode(".png", raw)
    with atomic_write(path) as f:
        f.write(buf.tobytes())


def read_middlebury_calib(path: str | Path) -> dict[str, float]:
    """The scalar entries of a Middlebury/ETH3D ``calib.txt`` (``ndisp``, ``baseline``, ``doffs``,
    ``width``, ...) as floats; the ``cam0``/``cam1`` matrices are skipped. Missing or unreadable: {}."""
    out: dict[str, float] = {}
    try:
        text = Path(path).read_text(errors="replace")
    except OSError:
        return out
    for line in text.splitlines():
        key, sep, value = line.partition("=")
        if not sep or value.strip().startswith("["):
            continue
        try:
            out[key.strip()] = float(value)
        except ValueError:
            continue
    return out


def _read_scaled_png(path: Path, scale: float) -> tuple[np.ndarray, np.ndarray]:
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"{path}: cannot read disparity image")
    if raw.ndim == 3:
        raw = raw[..., 0]
    return raw.astype(np.float32) / float(scale), raw > 0


# --------------------------------------------------------------------------------------------
# Pairs and readers
# --------------------------------------------------------------------------------------------
@dataclasses.dataclass
class StereoPair:
    """One pair: images HxWx3 uint8 RGB; ``disp`` float32 (left view), ``valid``/``occ`` bool, or None."""

    name: str
    left: np.ndarray
    right: np.ndarray
    disp: np.ndarray | None = None
    valid: np.ndarray | None = None
    occ: np.ndarray | None = None
    meta: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class _Entry:
    name: str
    left: Path
    right: Path
    disp: Path | None = None
    disp_noc: Path | None = None
    occ: Path | None = None
    kind: str = ""          # how to read the disparity: kitti, pfm, png, middeval_mask
    scale: float = 1.0      # integer PNG disparity scale


class FolderReader:
    """Random access to the pairs of one dataset folder (see the module doc for layouts)."""

    def __init__(self, root: Path, layout: str, entries: list[_Entry], meta: dict | None = None) -> None:
        if not entries:
            raise DatasetError(f"{root}: {layout} layout but no stereo pairs found")
        self.root, self.layout, self.entries, self.meta = root, layout, entries, dict(meta or {})

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def names(self) -> list[str]:
        return [e.name for e in self.entries]

    @property
    def has_ground_truth(self) -> bool:
        return any(e.disp is not None for e in self.entries)

    def _rel(self, path: Path) -> str:
        """``path`` as the user would find it: relative to the folder given (left/0.png, not 0.png)."""
        try:
            return str(Path(path).relative_to(self.root))
        except ValueError:
            return str(path)

    def images(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """The left and right images of pair ``i`` only (no ground truth is read)."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"pair {i} out of range ({len(self)} pairs in {self.root})")
        e = self.entries[i]
        left, right = read_image(e.left), read_image(e.right)
        if left.shape != right.shape:
            raise DatasetError(
                f"{self._rel(e.left)} is {left.shape[1]}x{left.shape[0]} but {self._rel(e.right)} is "
                f"{right.shape[1]}x{right.shape[0]}")
        return left, right

    def __getitem__(self, i: int) -> StereoPair:
        left, right = self.images(i)
        e = self.entries[i]
        disp = valid = occ = None
        if e.disp is not None:
            if e.kind == "kitti":
                disp, valid = read_kitti_disparity(e.disp)
                if e.disp_noc is not None and e.disp_noc.is_file():
                    _, noc = read_kitti_disparity(e.disp_noc)
                    occ = valid & ~noc
            elif e.kind == "pfm":
                disp = read_pfm(e.disp)
                if disp.ndim == 3:
                    disp = disp[..., 0]
                valid = np.isfinite(disp) & (disp >= 0)
                disp = np.where(valid, disp, 0.0).astype(np.float32)
                if self.layout == "synthetic":
                    from cot_stereo_ros.metrics import truth_valid

                    valid &= truth_valid(disp)
            elif e.kind == "png":
                disp, valid = _read_scaled_png(e.disp, e.scale)
            else:  # pragma: no cover - entries are built here
                raise DatasetError(f"{e.disp}: unknown disparity kind {e.kind!r}")
            if disp.shape != left.shape[:2]:
                raise DatasetError(
                    f"{self._rel(e.disp)} is {disp.shape[1]}x{disp.shape[0]} but {self._rel(e.left)} is "
                    f"{left.shape[1]}x{left.shape[0]}")
            if e.occ is not None and e.occ.is_file():
                m = cv2.imread(str(e.occ), cv2.IMREAD_GRAYSCALE)
                if m is None or m.shape != disp.shape:
                    raise DatasetError(f"{e.occ}: cannot read occlusion mask of size {disp.shape[1]}x{disp.shape[0]}")
                if self.layout == "middlebury":  # mask0nocc: 255 non-occluded, 128 occluded, 0 invalid
                    occ = m == 128
                    valid &= m > 0
                else:
                    occ = m > 127
        meta = {"layout": self.layout, **self.meta}
        if self.layout == "middlebury":
            calib = read_middlebury_calib(e.left.parent / "calib.txt")
            if calib:
                meta["calib"] = calib
        return StereoPair(e.name, left, right, disp, valid, occ, meta)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]


def _first_dir(root: Path, *names: str) -> Path | None:
    for n in names:
        if (root / n).is_dir():
            return root / n
    return None


def _kitti_base(root: Path) -> Path:
    for base in (root, root / "training"):
        if _first_dir(base, "image_2", "colored_0", "image_0"):
            return base
    return root


def _kitti(root: Path, layout: str) -> FolderReader:
    base = _kitti_base(root)
    if layout == "kitti2015":
        ldir, rdir = base / "image_2", base / "image_3"
        occ_dir, noc_dir = base / "disp_occ_0", base / "disp_noc_0"
    else:
        ldir = _first_dir(base, "colored_0", "image_0")
        rdir = base / ("colored_1" if ldir.name == "colored_0" else "image_1")
        occ_dir, noc_dir = base / "disp_occ", base / "disp_noc"
    entries = []
    for lp in sorted(ldir.glob("*_10.png")):
        rp = rdir / lp.name
        if not rp.is_file():
            continue
        d = occ_dir / lp.name if (occ_dir / lp.name).is_file() else None
        if d is None and (noc_dir / lp.name).is_file():  # only non-occluded truth: no occlusion mask
            d, noc = noc_dir / lp.name, None
        else:
            noc = noc_dir / lp.name if (noc_dir / lp.name).is_file() else None
        entries.append(_Entry(lp.stem, lp, rp, d, noc, kind="kitti"))
    return FolderReader(root, layout, entries)


_OLD_MIDDLEBURY = (  # (left, right, disparity, scale rule)
    ("view1.png", "view5.png", "disp1.png", "2005"),
    ("im2.png", "im6.png", "disp2.png", "2003"),
    ("im2.ppm", "im6.ppm", "disp2.pgm", "2001"),
    ("scene1.row3.col3.ppm", "scene1.row3.col4.ppm", "truedisp.row3.col3.pgm", "tsukuba"),
)


def _old_scale(rule: str, left: Path) -> float:
    """Integer scale of an old Middlebury disparity PNG/PGM (stored value = scale * disparity)."""
    if rule == "2001":
        return 8.0
    if rule == "tsukuba":
        return 16.0
    img = cv2.imread(str(left), cv2.IMREAD_UNCHANGED)
    w = img.shape[1] if img is not None else 0
    if rule == "2005":  # FullSize ~1390 px wide: HalfSize x2, ThirdSize x3
        return float(min(3, max(1, round(1390 / max(w, 1)))))
    return float(min(4, max(1, round(1800 / max(w, 1)))))  # 2003: FullSize 1800 px: quarter x4


def _middlebury_scene(d: Path) -> _Entry | None:
    if (d / "im0.png").is_file() and (d / "im1.png").is_file():
        disp = next((d / n for n in ("disp0GT.pfm", "disp0.pfm") if (d / n).is_file()), None)
        occ = d / "mask0nocc.png" if (d / "mask0nocc.png").is_file() else None
        return _Entry(d.name, d / "im0.png", d / "im1.png", disp, None, occ, kind="pfm")
    for left, right, disp, rule in _OLD_MIDDLEBURY:
        if (d / left).is_file() and (d / right).is_file():
            dp = d / disp if (d / disp).is_file() else None
            return _Entry(d.name, d / left, d / right, dp, None, None, kind="png", scale=_old_scale(rule, d / left))
    return None


def _middlebury_dirs(root: Path) -> list[Path]:
    """Scene folders under root: its subfolders, or (MiddEval3/trainingQ/...) their subfolders."""
    subs = sorted(p for p in root.iterdir() if p.is_dir())
    scenes = [d for d in subs if _middlebury_scene(d) is not None]
    if scenes:
        return scenes
    return [d for s in subs for d in sorted(p for p in s.iterdir() if p.is_dir()) if _middlebury_scene(d) is not None]


def _middlebury(root: Path) -> FolderReader:
    one = _middlebury_scene(root)
    if one is not None:
        return FolderReader(root, "middlebury", [one])
    entries = []
    for d in _middlebury_dirs(root):
        e = _middlebury_scene(d)
        e.name = str(d.relative_to(root))
        entries.append(e)
    return FolderReader(root, "middlebury", entries)


def _sceneflow(root: Path) -> FolderReader:
    frames = _first_dir(root, "frames_cleanpass", "frames_finalpass")
    disp_root = root / "disparity"
    entries = []
    for lp in sorted(frames.rglob("*.png")):
        rel = lp.relative_to(frames)
        if "left" not in rel.parts[:-1]:
            continue
        parts = list(rel.parts)
        k = len(parts) - 1 - parts[::-1].index("left")
        rp = frames.joinpath(*parts[:k], "right", *parts[k + 1:])
        if not rp.is_file():
            continue
        dp = disp_root.joinpath(*parts[:-1], Path(parts[-1]).stem + ".pfm")
        entries.append(_Entry("/".join(parts[:k] + parts[k + 1:]), lp, rp, dp if dp.is_file() else None, kind="pfm"))
    return FolderReader(root, "sceneflow", entries)


def _synthetic(root: Path) -> FolderReader:
    try:
        meta = json.loads((root / "synthetic.json").read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{root / 'synthetic.json'}: unreadable: {exc}") from None
    entries = []
    for lp in sorted((root / "left").glob("*.png")):
        name = lp.stem
        dp = root / "disp_left" / f"{name}.pfm"
        op = root / "occ_left" / f"{name}.png"
        entries.append(_Entry(name, lp, root / "right" / lp.name, dp if dp.is_file() else None, None,
                              op if op.is_file() else None, kind="pfm"))
    return FolderReader(root, "synthetic", entries, {"rig": meta.get("rig", {})})


def _pairs(root: Path) -> FolderReader:
    rights = {p.stem: p for p in (root / "right").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES}
    entries = [_Entry(lp.stem, lp, rights[lp.stem]) for lp in sorted((root / "left").iterdir())
               if lp.suffix.lower() in IMAGE_SUFFIXES and lp.stem in rights]
    return FolderReader(root, "pairs", entries)


def detect_layout(root: str | Path) -> str:
    """The layout of a dataset folder (one of LAYOUTS); DatasetError when none matches."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: no such directory")
    if (root / "synthetic.json").is_file():
        return "synthetic"
    base = _kitti_base(root)
    if (base / "image_2").is_dir() and (base / "image_3").is_dir():
        return "kitti2015"
    if (((base / "colored_0").is_dir() and (base / "colored_1").is_dir())
            or ((base / "image_0").is_dir() and (base / "image_1").is_dir())):
        return "kitti2012"
    if _first_dir(root, "frames_cleanpass", "frames_finalpass") is not None:
        return "sceneflow"
    if _middlebury_scene(root) is not None or _middlebury_dirs(root):
        return "middlebury"
    if (root / "left").is_dir() and (root / "right").is_dir():
        return "pairs"
    raise DatasetError(
        f"{root}: no known stereo dataset layout (looked for synthetic.json, KITTI image_2/image_3 or "
        "colored_0/colored_1, Scene Flow frames_cleanpass, Middlebury im0/im1 scene folders, left/ + right/)"
    )


def open_folder(root: str | Path, layout: str | None = None) -> FolderReader:
    """A reader for a dataset folder; the layout is detected unless given."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: no such directory")
    layout = layout or detect_layout(root)
    if layout == "synthetic":
        return _synthetic(root)
    if layout in ("kitti2015", "kitti2012"):
        return _kitti(root, layout)
    if layout == "sceneflow":
        return _sceneflow(root)
    if layout == "middlebury":
        return _middlebury(root)
    if layout == "pairs":
        return _pairs(root)
    raise DatasetError(f"unknown dataset layout {layout!r} (known: {', '.join(LAYOUTS)})")


def save_synthetic_folder(samples: Iterable[Any], root: str | Path) -> Path:
    """Write synthetic samples (``synthetic.scenes.StereoSample``) in our folder layout; returns root.

    Files: ``left/NNNNNN.png``, ``right/NNNNNN.png``, ``disp_left/NNNNNN.pfm``,
    ``disp_right/NNNNNN.pfm``, ``occ_left/NNNNNN.png`` (255 = occluded) and ``synthetic.json``
    (rig, seeds, domain), each written atomically.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    records: list[dict] = []
    rig: dict = {}
    for i, s in enumerate(samples):
        name = f"{i:06d}"
        write_image(root / "left" / f"{name}.png", s.left)
        write_image(root / "right" / f"{name}.png", s.right)
        write_pfm(root / "disp_left" / f"{name}.pfm", s.disp_left)
        write_pfm(root / "disp_right" / f"{name}.pfm", s.disp_right)
        write_image(root / "occ_left" / f"{name}.png", (np.asarray(s.occ_left, bool) * 255).astype(np.uint8))
        r = s.rig
        rig = {"f": float(r.f), "baseline": float(r.baseline), "cx": float(r.cx), "cy": float(r.cy),
               "width": int(r.width), "height": int(r.height)}
        records.append({"name": name, "seed": int(getattr(s, "seed", 0)), "frame": int(getattr(s, "frame", 0)),
                        "domain": str(getattr(s, "domain", ""))})
    if not records:
        raise ValueError("save_synthetic_folder: no samples to write")
    with atomic_write(root / "synthetic.json", "w") as f:
        json.dump({"layout": "synthetic", "version": 1, "rig": rig, "samples": records}, f, indent=1)
    return root


def save_motorcycle_folder(root: str | Path) -> Path:
    """Write the real Middlebury 2014 "Motorcycle" pair that scikit-image installs (741x500,
    disparity ground truth, inf = unknown) as a Middlebury scene folder ``root/Motorcycle``
    (``im0.png``, ``im1.png``, ``disp0GT.pfm``): real photographs to score on, no download."""
    import importlib.util

    spec = importlib.util.find_spec("skimage")
    base = Path(list(spec.submodule_search_locations)[0]) / "data" if spec and spec.submodule_search_locations else None
    files = [base / n for n in ("motorcycle_left.png", "motorcycle_right.png", "motorcycle_disp.npz")] if base else []
    if not files or not all(f.is_file() for f in files):
        raise DatasetError("scikit-image's motorcycle stereo pair is not installed")
    scene = Path(root) / "Motorcycle"
    write_image(scene / "im0.png", read_image(files[0]))
    write_image(scene / "im1.png", read_image(files[1]))
    with np.load(files[2]) as z:
        write_pfm(scene / "disp0GT.pfm", z[z.files[0]].astype(np.float32))
    return Path(root)


def save_aloe_folder(src: str | Path, root: str | Path) -> Path:
    """Write the Middlebury 2006 "Aloe" pair of OpenCV's sample data (``src``: ``aloeL.jpg``,
    ``aloeR.jpg``, ``aloeGT.png`` with 0 = unknown; Debian's opencv-doc ships it) at half size as a
    Middlebury scene folder ``root/Aloe``: views area-averaged, the truth's every second pixel halved."""
    files = [Path(src) / n for n in ("aloeL.jpg", "aloeR.jpg", "aloeGT.png")]
    missing = [f.name for f in files if not f.is_file()]
    if missing:
        raise DatasetError(f"{src}: no {', '.join(missing)} (not OpenCV's sample data folder?)")
    left, right = read_image(files[0]), read_image(files[1])
    truth = cv2.imread(str(files[2]), cv2.IMREAD_UNCHANGED)
    if truth is None or truth.ndim != 2 or truth.shape != left.shape[:2] or right.shape != left.shape:
        raise DatasetError(f"{src}: the Aloe views and truth are not one size")
    h, w = truth.shape[0] // 2, truth.shape[1] // 2
    scene = Path(root) / "Aloe"
    for name, view in (("im0.png", left), ("im1.png", right)):
        write_image(scene / name, cv2.resize(view[: 2 * h, : 2 * w], (w, h), interpolation=cv2.INTER_AREA))
    half = truth[: 2 * h: 2, : 2 * w: 2].astype(np.float32) / 2
    write_pfm(scene / "disp0GT.pfm", np.where(half > 0, half, np.inf).astype(np.float32))
    return Path(root)


__all__: Sequence[str] = (
    "DatasetError", "FolderReader", "StereoPair", "LAYOUTS", "detect_layout", "open_folder", "read_pfm", "write_pfm",
    "read_image", "write_image", "read_kitti_disparity", "read_middlebury_calib", "write_kitti_disparity",
    "save_synthetic_folder",
    "save_motorcycle_folder", "save_aloe_folder",
)

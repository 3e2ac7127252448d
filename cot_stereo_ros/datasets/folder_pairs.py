"""Rectified pairs from dataset folders, for adaptation without a bag (``train_from_bag FOLDER``).

``FolderPairs`` has the interface of the bag pair cache (``len``, ``load(i) -> (left, right)``,
``info``, ``path``), so the adaptation workflow takes either. Only images are read: a folder's
ground truth, if it has any, is never loaded (adaptation is unsupervised; scoring is
``evaluate``'s job). Layouts: every one ``datasets.readers`` knows, including plain ``left/`` +
``right/`` image folders.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cot_stereo_ros.datasets.readers import DatasetError, FolderReader, detect_layout, open_folder

BAG_SUFFIXES = (".bag", ".mcap", ".db3")


def has_bag_files(folder: Path) -> bool:
    """Whether a folder holds bag files (ROS 1 .bag, ROS 2 .mcap/.db3)."""
    return any(next(folder.glob(f"*{s}"), None) is not None for s in BAG_SUFFIXES)


def is_pair_folder(path: str | Path) -> bool:
    """A folder of rectified pairs: a directory in a known dataset layout that is not a bag folder."""
    p = Path(path).expanduser()
    if not p.is_dir() or (p / "metadata.yaml").is_file() or has_bag_files(p):
        return False
    try:
        detect_layout(p)
    except DatasetError:
        return False
    return True


class FolderPairs:
    """The pairs of one or more dataset folders, in order, as one pair source."""

    def __init__(self, roots: Sequence[str | Path]) -> None:
        if not roots:
            raise DatasetError("no pair folder given")
        self.readers: list[FolderReader] = [open_folder(Path(r).expanduser()) for r in roots]
        self._items = [(k, i) for k, r in enumerate(self.readers) for i in range(len(r))]
        self.path = Path(roots[0]).expanduser()
        first = self.load(0)[0]
        self.info: dict[str, Any] = {
            "image_size": [int(first.shape[1]), int(first.shape[0])],
            "topics": None,
            "summary": [f"{r.layout} folder {r.root}: {len(r)} pairs (images only)" for r in self.readers],
        }

    def __len__(self) -> int:
        return len(self._items)

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        k, j = self._items[i]
        return self.readers[k].images(j)

"""Clips of annotated frames for the regression tasks (docs/reference.md, sections 6.1 and 6.2): images on disk or
inside a zip (``archive.zip@member``), resized, ImageNet-normalised, as [3, T, H, W]."""

from __future__ import annotations

import zipfile
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch

from compass.data.annotations import Frame
from compass.data.loader import IMAGENET_MEAN, IMAGENET_STD
from compass.errors import DecodeError, MissingFileError

__all__ = ["ClipDataset", "read_image"]

_ZIPS: dict[str, zipfile.ZipFile] = {}


def read_image(root: Path, rel: str) -> np.ndarray:
    """RGB uint8 (H, W, 3) of `rel` under `root`; ``archive.zip@member`` reads from a zip.

    Raises:
        MissingFileError, DecodeError: naming the file.
    """
    if ".zip@" in rel:
        archive, member = rel.split("@", 1)
        path = root / archive
        if str(path) not in _ZIPS:
            if not path.is_file():
                raise MissingFileError(f"{path}: archive not found")
            _ZIPS[str(path)] = zipfile.ZipFile(path)
        try:
            data = np.frombuffer(_ZIPS[str(path)].read(member.strip("/")), np.uint8)
        except KeyError:
            raise MissingFileError(f"{path}@{member}: not in the archive") from None
        img = cv2.imdecode(data, cv2.IMREAD_COLOR)
        name = f"{path}@{member}"
    else:
        path = root / rel
        if not path.is_file():
            raise MissingFileError(f"{path}: image not found")
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        name = str(path)
    if img is None:
        raise DecodeError(f"{name}: cannot decode the image")
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))


class ClipDataset(torch.utils.data.Dataset[tuple[torch.Tensor, torch.Tensor]]):
    """(clip [3, T, H, W] float, target of the last frame) pairs.

    Args:
        root: Folder the annotations' image paths are relative to.
        clips: Clips of frames (``compass.data.annotations.clips``).
        size: (H, W) the images are resized to.
        normalize_target: Maps a raw target to what the model regresses.
    """

    def __init__(self, root: Path, clips: Sequence[Sequence[Frame]], size: tuple[int, int],
                 normalize_target: object = None) -> None:
        self.root, self.clips, self.size = Path(root), list(clips), size
        self.normalize_target = normalize_target
        self.mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1, 1)
        self.std = torch.tensor(IMAGENET_STD).view(3, 1, 1, 1)

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        clip = self.clips[i]
        h, w = self.size
        frames = [cv2.resize(read_image(self.root, f.image), (w, h), interpolation=cv2.INTER_AREA) for f in clip]
        x = torch.from_numpy(np.stack(frames)).permute(3, 0, 1, 2).float() / 255  # (3, T, H, W)
        target = np.asarray(clip[-1].target, np.float32)
        if callable(self.normalize_target):
            target = self.normalize_target(target)
        return (x - self.mean) / self.std, torch.from_numpy(np.asarray(target, np.float32))

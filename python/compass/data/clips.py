"""Batches of annotated clips, for the downstream tasks and the pretraining's probes (docs/reference.md,
sections 6.1 and 6.2).

Frames on disk go through the native loader: the clips are handed to ``compass._loader`` as an
in-memory manifest (one trajectory per clip), and Rust decodes, resizes and augments them in its
own threads, the same code path as pretraining. Images inside a zip (``archive.zip@member``, as
the reference car-racing set ships) are read with OpenCV in the main process instead, without
augmentation. Either way a batch is ``(x, y, index)``: x float32 [B, 3, T, H, W] ImageNet-
normalised, y the last frames' targets [B, outputs] as the model regresses them, index the
clips' positions in the list given.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from compass.data.annotations import Frame, read_video_annotations
from compass.data.annotations import clips as split_clips_of
from compass import _loader
from compass.data.loader import LoaderConfig, TorchClipLoader
from compass.utils.images import rgb_to_float
from compass.errors import DecodeError, MissingFileError

__all__ = ["ClipBatches", "Splits", "annotated_clips", "clip_manifest", "image_size", "read_image", "split_clips"]

# The share of each training video's frames that becomes validation where a set ships no
# validation file (its last frames, so that no validation frame sits between training frames).
CARVED_VALIDATION = 0.15

_ZIPS: dict[str, zipfile.ZipFile] = {}
Batch = tuple[torch.Tensor, torch.Tensor, np.ndarray]


# Bounds of the zip reader (the native loader's limits, and their environment variables): a
# member's expanded size, a decoded frame's size, and the members an archive may list.
DEFAULT_MAX_BYTES = 1 << 30
MAX_ZIP_MEMBERS = 10_000_000


def _limit(name: str) -> int:
    import os

    try:
        return int(os.environ.get(name, DEFAULT_MAX_BYTES))
    except ValueError:
        return DEFAULT_MAX_BYTES


def _open_zip(path: Path) -> zipfile.ZipFile:
    """The archive at `path`, its member list bounded.

    Raises:
        MissingFileError, DecodeError: naming the archive.
    """
    if not path.is_file():
        raise MissingFileError(f"{path}: archive not found")
    try:
        archive = zipfile.ZipFile(path)
    except Exception as e:  # zipfile raises BadZipFile, NotImplementedError, EOFError, struct.error, ...
        raise DecodeError(f"{path}: not a readable zip archive ({type(e).__name__}: {e})") from None
    if len(archive.infolist()) > MAX_ZIP_MEMBERS:
        raise DecodeError(f"{path}: {len(archive.infolist()):,} members, more than {MAX_ZIP_MEMBERS:,}")
    return archive


def _zip_member(root: Path, rel: str) -> tuple[bytes, str]:
    """The bytes of ``archive.zip@member`` under `root`, within the byte limits."""
    archive_rel, member = rel.split("@", 1)
    path = root / archive_rel
    _confined(root, path, rel)
    if str(path) not in _ZIPS:
        _ZIPS[str(path)] = _open_zip(path)
    name = f"{path}@{member}"
    try:
        info = _ZIPS[str(path)].getinfo(member.strip("/"))
    except KeyError:
        raise MissingFileError(f"{name}: not in the archive") from None
    limit = _limit("COMPASS_MAX_FILE_BYTES")
    if info.file_size > limit or info.compress_size > limit:
        raise DecodeError(f"{name}: {info.file_size} bytes expanded is over the limit of {limit} bytes per file "
                          "(raise COMPASS_MAX_FILE_BYTES if the file is right)")
    try:
        with _ZIPS[str(path)].open(info) as f:
            data = f.read(limit + 1)  # never more than the limit, whatever the header claims
    except Exception as e:  # a damaged member: zipfile's errors, zlib's, a bad CRC
        raise DecodeError(f"{name}: cannot read the member ({type(e).__name__}: {e})") from None
    if len(data) > limit:
        raise DecodeError(f"{name}: expands beyond the limit of {limit} bytes per file")
    return data, name


def _confined(root: Path, path: Path, rel: str) -> None:
    """Refuses a path that leaves the set's folder (an absolute path, ``..``).

    Raises:
        MissingFileError: `rel` points outside `root`.
    """
    try:
        path.resolve().relative_to(root.resolve())
    except ValueError:
        raise MissingFileError(f"{root}: {rel!r} points outside the set's folder") from None


def read_image(root: Path, rel: str) -> np.ndarray:
    """RGB uint8 (H, W, 3) of `rel` under `root`; ``archive.zip@member`` reads from a zip. Paths
    stay inside `root`; a zip member is bounded by ``COMPASS_MAX_FILE_BYTES`` expanded and its
    image by ``COMPASS_MAX_FRAME_BYTES`` decoded (the native loader's limits).

    Raises:
        MissingFileError, DecodeError: naming the file.
    """
    root = Path(root)
    if ".zip@" in rel:
        data, name = _zip_member(root, rel)
        buf = np.frombuffer(data, np.uint8)
        _check_frame_size(buf, name)
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    else:
        path = root / rel
        _confined(root, path, rel)
        if not path.is_file():
            raise MissingFileError(f"{path}: image not found")
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        name = str(path)
    if img is None:
        raise DecodeError(f"{name}: cannot decode the image")
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))


def _check_frame_size(encoded: np.ndarray, name: str) -> None:
    """Refuses an image whose header declares more pixels than ``COMPASS_MAX_FRAME_BYTES``
    allows, before it is decoded (a small file can declare a huge image). The header is read
    by Pillow (matplotlib's dependency), which reads no pixel to find the size."""
    import io as bytes_io

    from PIL import Image, UnidentifiedImageError

    limit = _limit("COMPASS_MAX_FRAME_BYTES")
    try:
        with Image.open(bytes_io.BytesIO(encoded.tobytes())) as image:
            width, height = image.size
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError) as e:
        raise DecodeError(f"{name}: not a readable image ({e})") from None
    size = width * height * 3
    if size > limit:
        raise DecodeError(f"{name}: a {width}x{height} image is {size} bytes decoded, over the limit of {limit} bytes "
                          "per frame (raise COMPASS_MAX_FRAME_BYTES if the file is right)")


def annotated_clips(root: Path, ann: str, target: str, clip_len: int, require_target: bool = True) -> list[Sequence[Frame]]:
    """The clips of `clip_len` frames of the annotation file `ann` in `root`, with `target` (an
    annotation key such as ``steering``) as each frame's target."""
    return split_clips_of(read_video_annotations(Path(root) / ann, target, require_target=require_target), clip_len)


@dataclass(frozen=True)
class Splits:
    """The clips of a task's training, validation and test parts, and how they were found."""

    train: list[Sequence[Frame]]
    val: list[Sequence[Frame]]
    test: list[Sequence[Frame]]
    note: str = ""


def split_clips(root: Path, files: tuple[str, str, str], target: str, clip_len: int) -> Splits:
    """The training, validation and test clips of the annotation `files` in `root`.

    A set without the validation file gets one: the last ``CARVED_VALIDATION`` of each training
    video's frames (the reference racing set ships training and test files only). A set without
    the test file but with the validation file (the reference drone set) is scored on that file
    as its test, and its validation is carved the same way. `note` says which happened.

    Raises:
        MissingFileError: The training file, or both of the others, are missing.
    """
    root = Path(root)
    train_f, val_f, test_f = files
    have_val, have_test = (root / val_f).is_file(), (root / test_f).is_file()
    note = ""
    if not have_test and have_val:
        test_f, have_val, have_test = val_f, False, True
        note = f"no {files[2]}: {val_f} is scored as the test part"
    if not have_test:
        raise MissingFileError(f"{root / test_f}: no test annotations (nor {root / val_f})")
    videos = read_video_annotations(root / train_f, target)
    if have_val:
        val = split_clips_of(read_video_annotations(root / val_f, target), clip_len)
    else:
        carved = {v: frames[len(frames) - max(1, round(CARVED_VALIDATION * len(frames))):] for v, frames in videos.items()}
        videos = {v: frames[: len(frames) - len(carved[v])] for v, frames in videos.items()}
        val = split_clips_of(carved, clip_len)
        note = "; ".join(filter(None, [note, f"validation carved from the last {100 * CARVED_VALIDATION:.0f} % of each "
                                             f"training video of {train_f}"]))
    test = split_clips_of(read_video_annotations(root / test_f, target), clip_len)
    return Splits(split_clips_of(videos, clip_len), val, test, note)


def image_size(root: Path, clip: Sequence[Frame]) -> tuple[int, int]:
    """(H, W) of the first frame of `clip`: from the file's header on disk, decoded from a zip."""
    if ".zip@" not in clip[0].image:
        info = _loader.probe_file(Path(root) / clip[0].image)
        return int(info["height"]), int(info["width"])
    h, w = read_image(Path(root), clip[0].image).shape[:2]
    return int(h), int(w)


def clip_manifest(clips: Sequence[Sequence[Frame]]) -> str:
    """A loader manifest with one trajectory per clip (id = its position), its frames as the
    ``rgb`` stream; the loader then samples exactly these clips, each once per epoch."""
    trajectories = [
        {"id": f"{k:07d}", "streams": {"rgb": {"kind": "image", "files": [f.image for f in clip],
                                               "timestamps": [0.1 * i for i in range(len(clip))]}}}
        for k, clip in enumerate(clips)
    ]
    return json.dumps({"version": 1, "trajectories": trajectories})


def _targets(clips: Sequence[Sequence[Frame]], outputs: int, to_model: Any) -> np.ndarray:
    """The last frames' targets (N, outputs) as the model regresses them; NaN where a clip has
    none (prediction on unlabelled frames)."""
    y = np.full((len(clips), outputs), np.nan, np.float32)
    for k, c in enumerate(clips):
        if c[-1].target:
            y[k] = c[-1].target
    return np.asarray(to_model(y), np.float32) if to_model is not None else y


class ClipBatches:
    """The batches of a list of clips, one pass an epoch.

    Args:
        root: Folder the frames' paths are relative to.
        clips: The clips (``compass.data.annotations.clips``).
        size: (H, W) of the model's input.
        batch_size: Clips per batch (the last batch may be smaller).
        shuffle: Shuffle each epoch (seeded by `seed` and the epoch).
        seed: Seed of shuffling and augmentation.
        crop_scale: Random-resized-crop area range, the same crop for every frame of a clip;
            (1, 1) is none.
        threads: Loader threads (0: every core).
        outputs: Components of a target.
        to_model: Maps raw targets to what the model regresses.
    """

    def __init__(self, root: Path, clips: Sequence[Sequence[Frame]], size: tuple[int, int], batch_size: int,
                 *, shuffle: bool = False, seed: int = 0, crop_scale: tuple[float, float] = (1.0, 1.0),
                 threads: int = 0, outputs: int = 1, to_model: Any = None) -> None:
        if not clips:
            raise ValueError(f"{root}: no clips to read")
        self.root, self.clips, self.size, self.batch_size = Path(root), list(clips), size, batch_size
        self.targets = _targets(self.clips, outputs, to_model)
        self.native = not any(".zip@" in f.image for c in self.clips for f in c)
        self._epoch = 0
        self.shuffle, self.seed = shuffle, seed
        # A training batch of one clip cannot be batch-normalised: that clip (another each epoch,
        # as they are shuffled) waits for the next epoch.
        self.drop_last = shuffle and len(self.clips) > 1 and len(self.clips) % batch_size == 1
        if self.native:
            dataset = _loader.Dataset(self.root, modalities=["rgb"], manifest=clip_manifest(self.clips))
            # Trajectory k of the index is clip int(id); the index keeps the manifest's order,
            # but the ids say so without relying on it.
            self._clip_of = np.array([int(t["id"]) for t in dataset.trajectories()], np.int64)
            config = LoaderConfig(modalities=("rgb",), batch_size=batch_size, num_blocks=1,
                                  block_len=len(self.clips[0]), start_step=0, size=size, shuffle=shuffle, seed=seed,
                                  drop_last=self.drop_last, allow_overlap=True, crop_scale=crop_scale,
                                  num_threads=threads)
            self._loader: TorchClipLoader | None = TorchClipLoader(dataset, config)
        else:
            self._loader = None

    def __len__(self) -> int:
        return len(self.clips) // self.batch_size if self.drop_last else -(-len(self.clips) // self.batch_size)

    def set_epoch(self, epoch: int) -> None:
        """The next pass is epoch `epoch` (its shuffle and augmentation)."""
        self._epoch = epoch
        if self._loader is not None:
            self._loader.set_epoch(epoch)

    def __iter__(self) -> Iterator[Batch]:
        if self._loader is not None:
            for batch in self._loader:
                index = self._clip_of[batch["traj_index"].numpy()]
                x = rgb_to_float(batch["rgb"][:, 0])  # (B, 3, T, H, W)
                yield x, torch.from_numpy(self.targets[index]), index
        else:
            yield from self._read_in_process()
        self._epoch += 1

    def _read_in_process(self) -> Iterator[Batch]:
        order = np.arange(len(self.clips))
        if self.shuffle:
            order = np.random.default_rng([self.seed, self._epoch]).permutation(order)
        h, w = self.size
        for start in range(0, len(order) - (1 if self.drop_last else 0), self.batch_size):
            index = order[start:start + self.batch_size]
            xs = []
            for k in index:
                frames = [cv2.resize(read_image(self.root, f.image), (w, h), interpolation=cv2.INTER_AREA)
                          for f in self.clips[k]]
                xs.append(torch.from_numpy(np.stack(frames)).permute(3, 0, 1, 2))  # (3, T, H, W)
            x = rgb_to_float(torch.stack(xs))
            yield x, torch.from_numpy(self.targets[index]), index

    def close(self) -> None:
        """Stops the loader's threads."""
        if self._loader is not None:
            self._loader.close()

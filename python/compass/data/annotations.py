"""Readers of the reference fine-tuning code's annotation files (docs/reference.md, sections 6.1 and 6.2).

Both tasks use the same "video" JSON: ``{"type": "video", "ann": {video: [frame, ...]}}``, each
frame a dict with ``img_rel_path`` (relative to the dataset folder, or ``archive.zip@member``),
``timestamp`` and the target: ``steering`` (car racing) or ``vel`` = [vx, vy, vz, vyaw]
(drone). The drone task also has a text form, lines ``img_rel_path,vx,vy,vz,vyaw``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from compass.errors import MissingFileError, ParseError

__all__ = ["Frame", "clips", "read_drone_txt", "read_video_annotations"]


@dataclass(frozen=True)
class Frame:
    """One annotated frame: its image, time and target values."""

    video: str
    image: str
    timestamp: float
    target: tuple[float, ...]


def _number(path: Path, where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ParseError(f"{path}: {where}: expected a finite number, got {value!r}")
    return float(value)


def read_video_annotations(path: str | Path, target: str, require_target: bool = True) -> dict[str, list[Frame | None]]:
    """Reads a video annotation JSON.

    Args:
        path: The ``*_ann.json`` file.
        target: ``"steering"`` (one number) or ``"vel"`` (four numbers).
        require_target: A frame without the target is invalid (training, scoring); False keeps
            it with an empty target (prediction on new frames).

    Returns:
        Per video, its frames in order; ``None`` where a frame lacks ``img_rel_path`` or the
        target (the reference code treats those as invalid and keeps no clip through them).

    Raises:
        MissingFileError: The file does not exist.
        ParseError: Not JSON, or not the video format (the message says where).
    """
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"{path}: annotation file not found")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ParseError(f"{path}:{e.lineno}: not JSON: {e.msg}") from None
    except RecursionError:
        raise ParseError(f"{path}: nested too deeply to be an annotation file") from None
    except (UnicodeDecodeError, OSError) as e:
        raise ParseError(f"{path}: cannot read it as text ({e})") from None
    if not isinstance(data, dict) or data.get("type") != "video" or not isinstance(data.get("ann"), dict):
        raise ParseError(f'{path}: expected {{"type": "video", "ann": {{video: [frames]}}}}')
    out: dict[str, list[Frame | None]] = {}
    for video, frames in data["ann"].items():
        if not isinstance(frames, list):
            raise ParseError(f"{path}: video {video!r}: frames must be a list")
        parsed: list[Frame | None] = []
        for i, f in enumerate(frames):
            where = f"video {video!r} frame {i}"
            if not isinstance(f, dict):
                raise ParseError(f"{path}: {where}: expected an object")
            if "img_rel_path" not in f or (require_target and target not in f):
                parsed.append(None)
                continue
            if target not in f:
                parsed.append(Frame(video=video, image=str(f["img_rel_path"]),
                                    timestamp=_number(path, where, f.get("timestamp", float(i))), target=()))
                continue
            raw = f[target]
            values = raw if isinstance(raw, list) else [raw]
            expected = 4 if target == "vel" else 1
            if len(values) != expected:
                raise ParseError(f"{path}: {where}: {target} needs {expected} number(s), got {raw!r}")
            parsed.append(
                Frame(
                    video=video,
                    image=str(f["img_rel_path"]),
                    timestamp=_number(path, where, f.get("timestamp", float(i))),
                    target=tuple(_number(path, where, v) for v in values),
                )
            )
        out[video] = parsed
    return out


def read_drone_txt(path: str | Path) -> list[Frame]:
    """Reads the drone task's text annotations: ``img_rel_path,vx,vy,vz,vyaw`` per line."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"{path}: annotation file not found")
    frames = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split(",")
        if len(parts) != 5:
            raise ParseError(f"{path}:{n}: expected img_rel_path,vx,vy,vz,vyaw")
        try:
            vel = tuple(float(p) for p in parts[1:])
        except ValueError:
            raise ParseError(f"{path}:{n}: velocities must be numbers") from None
        frames.append(Frame(video="", image=parts[0], timestamp=float(n - 1), target=vel))
    return frames


def clips(videos: dict[str, list[Frame | None]], length: int) -> list[Sequence[Frame]]:
    """Sliding windows of `length` valid frames (stride 1) inside each video, as the reference
    code builds them; a window through an invalid frame is left out."""
    out: list[Sequence[Frame]] = []
    for frames in videos.values():
        for start in range(len(frames) - length + 1):
            window = frames[start : start + length]
            if all(f is not None for f in window):
                out.append([f for f in window if f is not None])
    return out

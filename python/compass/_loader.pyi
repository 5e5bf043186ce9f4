# Hand-written stubs for the Rust extension `compass._loader` (rust/src/python/). They mirror
# every definition made there; tests/loader/test_stubs.py checks them with mypy.stubtest.
from os import PathLike
from typing import Any, final

import numpy as np
import numpy.typing as npt

__version__: str
__all__ = ["ClipLoader", "Dataset", "__version__", "decode_file", "load_frame", "loader_defaults", "probe_file", "synth_render",
           "synth_write_frames"]

_Path = str | PathLike[str]

@final
class Dataset:
    def __new__(
        cls,
        root: _Path,
        layout: str | None = None,
        envs: list[str] | None = None,
        difficulties: list[str] | None = None,
        trajectories: list[str] | None = None,
        modalities: list[str] | None = None,
        rate: float = 10.0,
        exclude: list[str] | None = None,
        on_error: str = "raise",
        manifest: str | None = None,
    ) -> Dataset: ...
    @property
    def root(self) -> str: ...
    @property
    def skipped(self) -> list[tuple[str, str]]: ...
    @property
    def layout(self) -> str: ...
    @property
    def index_seconds(self) -> float: ...
    @property
    def num_frames(self) -> int: ...
    def __len__(self) -> int: ...
    def trajectories(self) -> list[dict[str, Any]]: ...
    def stream_files(self, trajectory: int, stream: str) -> list[str]: ...
    def stream_times(self, trajectory: int, stream: str) -> list[float]: ...
    def poses(self, trajectory: int) -> list[list[float]]: ...
    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]: ...

@final
class ClipLoader:
    def __new__(
        cls,
        dataset: Dataset,
        modalities: list[str],
        *,
        batch_size: int = 8,
        num_blocks: int = 4,
        block_len: int = 1,
        frame_stride: int = 1,
        start_step: int = 0,
        size: tuple[int, int] = (128, 128),
        shuffle: bool = True,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        drop_last: bool = True,
        allow_overlap: bool = False,
        hard_negatives: int = 0,
        min_gap: int = 0,
        anchor: str | None = None,
        align: str = "nearest",
        tolerance: float | None = None,
        crop_scale: tuple[float, float] = (1.0, 1.0),
        crop_ratio: tuple[float, float] = (0.75, 1.3333333333333333),
        hflip: float = 0.0,
        color_jitter: tuple[float, float, float] = (0.0, 0.0, 0.0),
        depth_mode: str = "nearest",
        depth_scale: float = 1.0,
        depth_max: float | None = None,
        flow_scale: float = 1.0,
        check_finite: bool = True,
        num_threads: int = 0,
        prefetch: int = 2,
        on_error: str = "raise",
        cache_bytes: int = 0,
        cache_dir: _Path | None = None,
    ) -> ClipLoader: ...
    def __len__(self) -> int: ...
    def __iter__(self) -> ClipLoader: ...
    def __next__(self) -> dict[str, Any]: ...
    @property
    def epoch(self) -> int: ...
    @property
    def num_clips(self) -> int: ...
    @property
    def num_threads(self) -> int: ...
    def state_dict(self) -> dict[str, int]: ...
    def load_state_dict(self, state: dict[str, int]) -> None: ...
    def set_epoch(self, epoch: int) -> None: ...
    def stats(self) -> dict[str, Any]: ...
    def close(self) -> None: ...

def decode_file(path: _Path) -> npt.NDArray[Any]: ...
def loader_defaults() -> dict[str, Any]: ...
def probe_file(path: _Path) -> dict[str, Any]: ...
def load_frame(
    path: _Path,
    kind: str,
    size: tuple[int, int],
    depth_mode: str = "nearest",
    depth_scale: float = 1.0,
    depth_max: float | None = None,
    flow_scale: float = 1.0,
) -> npt.NDArray[np.generic]: ...
def synth_render(scene: str, pose: list[float] | tuple[float, ...], size: tuple[int, int]) -> dict[str, npt.NDArray[Any]]: ...
def synth_write_frames(
    scene: str,
    poses: list[list[float]],
    size: tuple[int, int],
    out_dir: _Path,
    layout: str = "tartanair",
    start: int = 0,
    end: int | None = None,
    num_threads: int = 0,
) -> None: ...

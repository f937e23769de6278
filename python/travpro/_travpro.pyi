"""Type stubs of the native module travpro._travpro (python/src/lib.rs)."""

import os
import pathlib
from collections.abc import Sequence
from typing import Literal, Union, overload

import numpy as np
import numpy.typing as npt

_Path = Union[str, "os.PathLike[str]"]
_Order = Literal["rgb", "bgr", "rgba", "bgra", "mono"]
_Frame = npt.NDArray[np.uint8]
_Map = npt.NDArray[np.float32]

class TravproError(RuntimeError):
    """An error from the engine (model or site file, GPU); the message is the engine's."""

class DeviceLostError(TravproError):
    """The GPU device is lost: this Engine fails from now on (rebuild it or restart the process)."""

class Engine:
    """A model on the GPU: camera frames in, maps out.

    model: a packed model file, or None for the embedded demo model. site: a site adapter
    file or None. precision: "f32", "f16" or "auto". gpu: the adapter index of `travpro info`
    (None: WGPU_BACKEND / WGPU_ADAPTER_NAME decide).
    """

    def __init__(
        self,
        model: _Path | None = None,
        site: _Path | None = None,
        precision: Literal["f32", "f16", "auto"] = "f32",
        gpu: int | None = None,
    ) -> None: ...
    @property
    def grid(self) -> tuple[int, int]:
        """The output grid (grid_h, grid_w)."""
    @property
    def input_size(self) -> tuple[int, int]:
        """The model's input size (width, height)."""
    @property
    def adapter(self) -> str:
        """The GPU adapter's name."""
    @property
    def in_flight(self) -> int:
        """Stream frames pushed and not yet returned (0 or 1)."""
    def infer(self, frame: _Frame, order: _Order = "rgb") -> tuple[_Map, _Map]:
        """One frame -> (pi, d), float32 [grid_h, grid_w]."""
    def infer_batch(self, frames: Sequence[_Frame] | _Frame, order: _Order = "rgb") -> list[tuple[_Map, _Map]]:
        """Several frames (a sequence, or one [N, H, W, C] array) -> [(pi, d), ...]."""
    def features(self, frame: _Frame, order: _Order = "rgb") -> _Map:
        """The head features phi, float32 [grid_h, grid_w, C']."""
    def push(self, frame: _Frame, order: _Order = "rgb") -> tuple[_Map, _Map] | None:
        """Streaming: submits frame, returns the previous frame's maps (None for the first)."""
    def flush(self) -> tuple[_Map, _Map] | None:
        """The last pushed frame's maps, or None when none is in flight."""
    def set_site(self, path: _Path | None) -> None:
        """Activates a site adapter file (cached by path until it changes), or none with None."""

class Teacher:
    """The teacher readout through a prototype bank file."""

    def __init__(self, bank: _Path) -> None: ...
    @property
    def k(self) -> int:
        """K, the number of prototypes."""
    @property
    def c(self) -> int:
        """C, the token width."""
    @overload
    def run(self, tokens: npt.NDArray[np.float32], alpha: Literal[False] = False) -> _Map: ...
    @overload
    def run(self, tokens: npt.NDArray[np.float32], alpha: Literal[True]) -> tuple[_Map, _Map]: ...

class Projection:
    """The maps of one camera on the ground grid of its camera file (`score --camera`'s)."""

    def __init__(
        self,
        camera_toml_path: _Path,
        frame_size: tuple[int, int],
        camera_info: object | None = None,
    ) -> None:
        """frame_size is (width, height); camera_info a CameraInfo message or a dict with width,
        height, distortion_model, d, k, p, whose intrinsics replace the file's."""
    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols): rows along y, columns along x."""
    @property
    def resolution(self) -> float: ...
    @property
    def origin(self) -> tuple[float, float, float]:
        """Cell (0, 0)'s corner (x_min, y_min, ground_z) in base_frame."""
    @property
    def base_frame(self) -> str: ...
    @property
    def frame_size(self) -> tuple[int, int]: ...
    @property
    def seen_cells(self) -> int: ...
    @property
    def warning(self) -> str | None: ...
    def apply(self, pi: _Map, d: _Map) -> tuple[_Map, _Map, npt.NDArray[np.int8]]:
        """(bev_pi, bev_d, cost): NaN and -1 where unknown, 100 lethal, 1..99 from d."""
    def pixels(self) -> npt.NDArray[np.float32]:
        """Each cell's (u', v') in the frame, [rows, cols, 2], NaN where unseen."""

def auroc(scores: npt.NDArray[np.float32], labels: npt.NDArray[np.bool_]) -> float:
    """Exact AUROC (ties counted half); ValueError when a class is empty."""

def coverage(mask: npt.NDArray[np.bool_], grid: tuple[int, int]) -> npt.NDArray[np.float64]:
    """A pixel mask pooled to the grid (adaptive average pooling), float64."""

def region_score(d: _Map, mask: npt.NDArray[np.bool_]) -> float | None:
    """Sum(c*d)/Sum(c) over the mask's coverage c; None for an empty region."""

def pairwise_accuracy(pos: npt.NDArray[np.floating], neg: npt.NDArray[np.floating]) -> float:
    """Fraction of pairs with pos > neg (ties are wrong)."""

def jobs(
    inputs: Sequence[_Path], output: _Path, shard: tuple[int, int] | None = None
) -> list[tuple[pathlib.Path, pathlib.Path]]:
    """The (input, output stem) pairs `travpro score INPUTS -o OUTPUT [--shard K/N]` scores."""

def read_image(path: _Path) -> _Frame:
    """A PNG/JPEG decoded to RGB uint8 [H, W, 3] with the CLI's decoder."""

def write_outputs(
    stem: _Path,
    image: _Frame,
    pi: _Map,
    d: _Map,
    features: _Map | None = None,
    save: str = "preference,nonground,png",
) -> None:
    """Writes what `travpro score --save SAVE` writes for one image (the same writer)."""

def decode_image(data: bytes | bytearray | npt.NDArray[np.uint8]) -> _Frame:
    """PNG/JPEG bytes in memory decoded to RGB uint8 [H, W, 3] with the CLI's decoder."""

def overlay_png(image: _Frame, pi: _Map, d: _Map, order: _Order = "rgb") -> bytes:
    """The overlay PNG `travpro score --save png` writes, as bytes (same pixels, same writer)."""

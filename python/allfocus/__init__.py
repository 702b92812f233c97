"""allfocus: All-In-Focus images and depth maps from microscope focal stacks.

numpy in, numpy out; the Rust library (wgpu GPU path, fast CPU path) does the
work with the GIL released. ``stack`` runs the pipeline of ``allfocus stack``
(alignment, stacking, depth filter, fusion) with the command's options and
defaults; ``Stacker`` stacks frame by frame as they arrive; ``locate`` finds
finger tips and spheres in 3-D; ``simulate`` renders a stack with its truth.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Dict, Iterable, Optional, Sequence, Tuple, Union

import numpy as np

from . import _allfocus
from ._allfocus import StackResult, __version__

__all__ = ["stack", "Stacker", "StackResult", "locate", "simulate", "__version__"]

#: The options of ``stack`` beyond its named ones: ``allfocus stack``'s
#: flags, with the command's defaults.
STACK_OPTIONS: Dict[str, Any] = {
    "align": "auto",
    "align_model": "similarity",
    "align_reference": None,
    "align_exposure": False,
    "crop": False,
    "depth_filter": "edge-aware",
    "halo_radius": 20,
    "fusion": "depth",
    "adapter": None,
    "all_files": False,
    "series": None,
    "strict": False,
}

PathLike = Union[str, "os.PathLike[str]"]


def _check_options(options: Dict[str, Any], allowed: Iterable[str], fn: str) -> None:
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise TypeError(f"{fn}() got unexpected keyword argument(s): {', '.join(unknown)}")


def _frame(a: Any, what: str) -> np.ndarray:
    """One frame as a C-contiguous uint8/uint16 (Y, X) or (Y, X, 3) array,
    copied only when it is not contiguous."""
    if not isinstance(a, np.ndarray):
        raise TypeError(f"{what} must be a numpy array, got {type(a).__name__}")
    if a.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"{what} has dtype {a.dtype}: frames must be uint8 or uint16")
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise ValueError(f"{what} has shape {a.shape}: a frame is (Y, X) or (Y, X, 3)")
    if a.ndim == 3 and a.dtype != np.uint8:
        raise TypeError(f"{what}: RGB frames must be uint8")
    if 0 in a.shape:
        raise ValueError(f"{what} has shape {a.shape}: frames must be at least 1x1")
    # Non-contiguous or negative strides: one copy. Byte-swapped: one copy.
    if not a.dtype.isnative:
        a = a.astype(a.dtype.newbyteorder("="))
    return np.ascontiguousarray(a)


def _frames(frames: Any) -> list:
    """A (Z, Y, X[, 3]) array or a sequence of frames as a list of frames."""
    if isinstance(frames, np.ndarray):
        if frames.dtype not in (np.uint8, np.uint16):
            raise TypeError(
                f"frames have dtype {frames.dtype}: they must be uint8 or uint16"
            )
        if not (frames.ndim == 3 or (frames.ndim == 4 and frames.shape[3] == 3)):
            raise ValueError(
                f"frames have shape {frames.shape}: a stack is (Z, Y, X) or (Z, Y, X, 3)"
            )
        if frames.shape[0] == 0:
            raise ValueError("no frames: a focal stack needs at least one frame")
        if not frames.flags.c_contiguous or not frames.dtype.isnative:
            frames = np.ascontiguousarray(frames, dtype=frames.dtype.newbyteorder("="))
        return list(frames)
    if isinstance(frames, (list, tuple)):
        if not frames:
            raise ValueError("no frames: a focal stack needs at least one frame")
        out = [_frame(f, f"frame {i}") for i, f in enumerate(frames)]
        first = out[0]
        for i, f in enumerate(out[1:], 1):
            if f.shape != first.shape or f.dtype != first.dtype:
                raise ValueError(
                    f"frame {i} is {f.shape} {f.dtype}, frame 0 {first.shape} {first.dtype}:"
                    " every frame of a stack has the same size and dtype"
                )
        return out
    raise TypeError(
        "frames must be a (Z, Y, X[, 3]) numpy array, a sequence of frames or a path,"
        f" got {type(frames).__name__}"
    )


def _paths(frames: Any) -> Optional[list]:
    if isinstance(frames, (str, os.PathLike)):
        return [os.fspath(frames)]
    if (
        isinstance(frames, (list, tuple))
        and frames
        and all(isinstance(f, (str, os.PathLike)) for f in frames)
    ):
        return [os.fspath(f) for f in frames]
    return None


def stack(
    frames: Any,
    *,
    swing_um: Optional[float] = None,
    descending: bool = False,
    measure: str = "iqm",
    area_radius: Optional[int] = None,
    dispersion_radius: Optional[int] = None,
    backend: str = "auto",
    **options: Any,
) -> StackResult:
    """Stack a focal sweep into an All-In-Focus image and depth maps.

    ``frames``: a (Z, Y, X) or (Z, Y, X, 3) uint8/uint16 array, a sequence of
    (Y, X) or (Y, X, 3) arrays, or a path (a folder, a list of files, a
    multi-page TIFF). Plane k is the k-th frame (the last one first with
    ``descending``). Options and defaults are ``allfocus stack``'s:
    ``swing_um`` (SWING, default 1 µm per plane), ``measure`` (iqm, mlap,
    tenengrad, variance), ``area_radius`` (7), ``dispersion_radius`` (1),
    ``backend`` (auto, cpu, gpu) and, in ``options``, those of
    ``STACK_OPTIONS`` (``align``, ``align_model``, ``align_reference``,
    ``align_exposure``, ``crop``, ``depth_filter``, ``halo_radius``, ``fusion``, ``adapter``,
    ``all_files``, ``series``, ``strict``).
    """
    _check_options(options, STACK_OPTIONS, "stack")
    opts = dict(STACK_OPTIONS)
    opts.update(options)
    opts.update(
        swing_um=swing_um,
        descending=descending,
        measure=measure,
        area_radius=area_radius,
        dispersion_radius=dispersion_radius,
        backend=backend,
    )
    paths = _paths(frames)
    if paths is not None:
        return _allfocus.stack_paths(paths, opts)
    for k in ("all_files", "series", "strict"):
        if opts[k] not in (None, False):
            raise ValueError(f"{k} applies to folder inputs only")
    return _allfocus.stack_arrays(_frames(frames), opts)


class Stacker:
    """A streaming stacker: ``push`` frames as they arrive (any plane order),
    ``finish`` the sweep, then push the next sweep.

    ``format`` is "gray8", "gray16" or "rgb8". Options as ``stack``'s
    (``swing_um``, ``measure``, ``area_radius``, ``dispersion_radius``,
    ``backend``, ``depth_filter``, ``halo_radius``, ``adapter``), except that
    the frames are not aligned and the AIF is the per-pixel selection
    (``fusion="select"``, the acquisition API's default: no frame is kept);
    ``fusion="depth"`` keeps a copy of every frame of the sweep for it.
    """

    _OPTIONS = ("depth_filter", "halo_radius", "fusion", "adapter")

    def __init__(
        self,
        width: int,
        height: int,
        planes: int,
        *,
        format: str = "gray8",
        swing_um: Optional[float] = None,
        measure: str = "iqm",
        area_radius: Optional[int] = None,
        dispersion_radius: Optional[int] = None,
        backend: str = "auto",
        **options: Any,
    ) -> None:
        _check_options(options, self._OPTIONS, "Stacker")
        opts: Dict[str, Any] = {
            "depth_filter": "edge-aware",
            "halo_radius": 20,
            "fusion": "select",
            "adapter": None,
        }
        opts.update(options)
        opts.update(
            swing_um=swing_um,
            measure=measure,
            area_radius=area_radius,
            dispersion_radius=dispersion_radius,
            backend=backend,
        )
        self.width, self.height, self.planes, self.format = width, height, planes, format
        self._inner = _allfocus.Stacker(width, height, planes, format, opts)

    def push(self, frame: np.ndarray, plane: int) -> None:
        """Push the frame taken at focal plane ``plane`` (0 <= plane < planes)."""
        if isinstance(plane, bool) or not isinstance(plane, (int, np.integer)):
            raise TypeError(f"plane must be an int, got {type(plane).__name__}")
        if plane < 0:
            raise ValueError(f"plane index {plane} is out of range: the sweep has"
                             f" {self.planes} planes (0..{self.planes})")
        self._inner.push(_frame(frame, "frame"), int(plane))

    @property
    def planes_pushed(self) -> int:
        """Planes pushed in the current sweep."""
        return self._inner.planes_pushed

    @property
    def backend(self) -> str:
        """The backend chosen: "cpu" or "gpu"."""
        return self._inner.backend

    def finish(self) -> StackResult:
        """End the sweep and return its result; the stacker is then ready for
        the next sweep."""
        return self._inner.finish()


def simulate(
    scene: str = "microhand", seed: int = 1, **options: Any
) -> Tuple[np.ndarray, Dict[str, Any]]:
    """Render a simulated focal stack: ``(frames, truth)``.

    ``frames`` is (Z, Y, X) in file order (plane ``truth["plane_index"][i]``;
    stack a down-sweep with ``descending=True``); ``truth`` is truth.json's
    dict plus the arrays ``aif``, ``depth_um`` and ``depth_mask``. Options as
    ``allfocus simulate``'s: ``width``, ``height`` (512), ``swing_um``,
    ``frame``, ``bit_depth`` (8), ``direction`` ("up"), ``vibration_um``,
    ``sphere_diameter_um``, ``pipette``, ``noise`` (True), ``breathing``,
    ``drift``, ``rotation``.
    """
    allowed = ("width", "height", "swing_um", "frame", "bit_depth", "direction",
               "vibration_um", "sphere_diameter_um", "pipette", "noise",
               "breathing", "drift", "rotation")
    _check_options(options, allowed, "simulate")
    return _allfocus.simulate(scene, seed, options)


def locate(result_or_path: Union[StackResult, PathLike, Sequence[PathLike]],
           **options: Any) -> Dict[str, Any]:
    """Locate finger tips, a pipette and spheres in 3-D: locate.json's dict.

    ``result_or_path``: a ``StackResult``, a ``stack`` result folder, or the
    frames of one sweep (as ``stack`` takes them, a simulator folder
    included). Options and defaults are ``allfocus locate``'s: ``fingers``,
    ``pipette``, ``spheres`` (default: fingers and spheres), ``method``
    (ltpm, silhouette, template), ``swing_um`` and ``um_per_px`` (default:
    the result's summary, the simulator's truth or the stack's metadata),
    ``layout`` (vertical, horizontal), ``descending``; ``out`` also writes
    locate.json and overlay.png there.
    """
    allowed = ("fingers", "pipette", "spheres", "method", "swing_um", "um_per_px",
               "layout", "descending", "out")
    _check_options(options, allowed, "locate")
    import json

    if isinstance(result_or_path, StackResult):
        text = _allfocus.locate_result(result_or_path, options)
    else:
        paths = _paths(result_or_path)
        if paths is None:
            raise TypeError("locate() takes a StackResult or a path")
        text = _allfocus.locate_paths(paths, options)
    return json.loads(text)

"""The napari plugin (npe2 manifest: napari.yaml): a reader for stack folders
and TIFF z-stacks, sample data from the simulator and the "All-in-focus"
widget. Nothing here imports napari or Qt: the functions return napari's
layer-data tuples."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any, Callable, Dict, List, Optional, Tuple

import numpy as np

import allfocus
from . import _allfocus

if TYPE_CHECKING:  # napari is optional: only its name is used here
    Image = Any
else:
    try:
        from napari.layers import Image
    except ImportError:
        Image = Any

LayerData = Tuple[Any, Dict[str, Any], str]
IMAGES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


def _is_stack(path: str) -> bool:
    if os.path.isdir(path):
        return any(f.lower().endswith(IMAGES) for f in os.listdir(path))
    return path.lower().endswith((".tif", ".tiff"))


def napari_get_reader(path: Any) -> Optional[Callable[[Any], List[LayerData]]]:
    """The reader of a stack folder or a TIFF z-stack, or None."""
    if isinstance(path, (list, tuple)):
        path = path[0] if len(path) == 1 else None
    if not isinstance(path, (str, os.PathLike)) or not _is_stack(os.fspath(path)):
        return None
    return read_stack


def read_stack(path: Any) -> List[LayerData]:
    """A focal stack as one (Z, Y, X[, 3]) image layer, scaled in µm when the
    file says so (ImageJ, OME-TIFF)."""
    if isinstance(path, (list, tuple)):
        path = path[0]
    frames, meta = _allfocus.load([os.fspath(path)], {})
    px = meta.get("um_per_px") or 1.0
    scale = (meta.get("plane_um") or 1.0, px, px)
    name = os.path.basename(os.path.normpath(os.fspath(path)))
    return [(frames, {"name": name, "scale": scale, "rgb": frames.ndim == 4}, "image")]


def sample_microhand() -> List[LayerData]:
    """The simulator's micro hand: 60 planes over 80 µm, 512×512."""
    frames, truth = allfocus.simulate("microhand", 1)
    px = truth["um_per_px"]
    return [(frames, {"name": "micro hand (simulated)",
                      "scale": (truth["plane_um"], px, px)}, "image")]


def all_in_focus(image: "Image", swing_um: float = 0.0, measure: str = "iqm",
                 backend: str = "auto") -> List[LayerData]:
    """Stack a (Z, Y, X[, 3]) image layer: adds its AIF and depth (µm) layers.

    SWING is ``swing_um`` or, when 0, the layer's z scale × Z."""
    data = np.asarray(image.data)
    scale = tuple(getattr(image, "scale", (1.0,) * data.ndim))
    if data.ndim not in (3, 4):
        raise ValueError(f"the layer is {data.ndim}-D: All-in-focus takes (Z, Y, X[, 3])")
    swing = swing_um if swing_um > 0 else float(scale[0]) * data.shape[0]
    r = allfocus.stack(data, swing_um=swing, measure=measure, backend=backend)
    yx = tuple(float(s) for s in scale[1:3])
    name = getattr(image, "name", "stack")
    return [
        (r.aif, {"name": f"{name} AIF", "scale": yx, "rgb": r.aif.ndim == 3}, "image"),
        (r.depth_um, {"name": f"{name} depth (µm)", "scale": yx, "colormap": "turbo",
                      "contrast_limits": (0.0, swing)}, "image"),
    ]

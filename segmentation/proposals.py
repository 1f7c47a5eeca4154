"""2D region proposals: where a user's own local 2D segmentation model plugs into the labelling.

The 3D split (segmentation.split2d) asks a *proposer* for the regions of every view's colour
image and keeps only the boundaries that agree across views. The default proposer is OpenCV's
graph segmentation (``GraphProposer``, no learned model: none is bundled or downloaded). A user
who has a 2D model on their own machine (an instance or panoptic segmenter, say) wraps it in a
function and passes it in:

- Python API: ``segment(source, c2w, proposer=my_regions)``;
- CLI: ``cloudstudio segment PROJECT --proposer my_module:my_regions`` or
  ``--proposer path/to/file.py:my_regions``.

Contract of a proposer: called with ``rgb`` (H, W, 3) uint8 of one view (captured or rendered by
the field), on the thread that runs the segmentation; returns (H, W) integer region ids, one id
per region (any non-negative integers; ``BOUNDARY`` (-2) and -1 mark pixels it does not assign).
The ids need not agree between views: only boundaries are used. ``check_regions`` turns a wrong
shape or type into an InputError that names the proposer.

Loading a proposer named on the command line imports the named module, i.e. runs the user's own
code, exactly like ``python -c "import my_module"`` would; nothing is unpickled, and nothing a
peer sends is ever loaded this way.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path
from typing import Callable

import numpy as np

from cloudstudio.io.errors import InputError

Proposer = Callable[[np.ndarray], np.ndarray]


class GraphProposer:
    """The default proposer: median filter + Felzenszwalb-Huttenlocher graph segmentation
    (OpenCV), tuned by a ``Split2DConfig`` (see split2d.region_labels)."""

    def __init__(self, cfg) -> None:
        self.cfg = cfg

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        from cloudstudio.segmentation.split2d import region_labels

        return region_labels(rgb, self.cfg)


def check_regions(regions, rgb: np.ndarray, name: str) -> np.ndarray:
    """``regions`` as an (H, W) int32 array matching ``rgb`` (H, W, 3); InputError otherwise."""
    arr = np.asarray(regions)
    h, w = rgb.shape[:2]
    if arr.shape != (h, w):
        raise InputError(f"The 2D proposer {name} returned an array of shape {arr.shape} for a {h}x{w} image.",
                         "It must return one integer region id per pixel: an array of shape (H, W).")
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.bool_)):
        raise InputError(f"The 2D proposer {name} returned {arr.dtype} values.",
                         "Region ids must be integers (convert a float mask with .astype(int)).")
    return arr.astype(np.int32, copy=False)


def proposer_name(proposer: Proposer) -> str:
    return getattr(proposer, "__qualname__", None) or type(proposer).__name__


def load_proposer(spec: str) -> Proposer:
    """``"module:function"`` or ``"path/to/file.py:function"`` -> that callable (see the module
    docstring: this imports, i.e. runs, the user's module). InputError on a bad spec."""
    module_part, sep, attr = spec.rpartition(":")
    if not sep or not module_part or not attr:
        raise InputError(f"--proposer {spec!r} does not name a function.",
                         "Write it as MODULE:FUNCTION or path/to/file.py:FUNCTION.")
    if module_part.endswith(".py"):
        path = Path(module_part).expanduser()
        if not path.is_file():
            raise InputError(f"The proposer file '{path}' does not exist.", "Check the path before the colon.")
        mod_name = f"cloudstudio_user_proposer_{path.stem}"
        spec_obj = importlib.util.spec_from_file_location(mod_name, path)
        module = importlib.util.module_from_spec(spec_obj)
        sys.modules[mod_name] = module
        try:
            spec_obj.loader.exec_module(module)
        except Exception as exc:
            sys.modules.pop(mod_name, None)
            raise InputError(f"Importing the proposer file '{path}' failed: {exc}",
                             "Fix the error in that file (run it with python to see the traceback).") from exc
    else:
        try:
            module = importlib.import_module(module_part)
        except ImportError as exc:
            raise InputError(f"The proposer module {module_part!r} cannot be imported: {exc}",
                             "Install it, or give the path of its .py file instead.") from exc
    fn = getattr(module, attr, None)
    if not callable(fn):
        raise InputError(f"{module_part!r} has no function {attr!r}.",
                         "Name a function that takes an (H, W, 3) uint8 image and returns (H, W) region ids.")
    return fn

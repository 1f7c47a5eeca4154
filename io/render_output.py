"""Image bytes of a rendered view, as `cloudstudio render` writes them (one encoder).

``encode_output(view, what, suffix)``: ``view`` has ``rgb`` (H, W, 3) in [0, 1], ``depth`` (H, W)
distance along each pixel-centre ray in capture units and ``accumulation`` (H, W) in [0, 1] (as
nerf.render_api.RenderedView); ``what`` names one of them. The encoding follows ``suffix``:

- ``.npy``: the array as float32 (raw);
- otherwise PNG: rgb 8-bit RGB; depth 16-bit grey holding the distance x 1000 (millimetres for
  metric captures; clipped to 0..65535); accumulation 8-bit grey.

numpy and Pillow (loaded when called, so the CLI's parser can import ``RENDER_OUTPUTS``); any
thread.
"""

from __future__ import annotations

import io

RENDER_OUTPUTS = ("rgb", "depth", "accumulation")


def encode_output(view, what: str, suffix: str) -> bytes:
    """Bytes of ``view``'s ``what`` image in the format of ``suffix`` (see the module docstring)."""
    import numpy as np
    from PIL import Image

    if what not in RENDER_OUTPUTS:
        raise ValueError(f"what must be one of {RENDER_OUTPUTS}, got {what!r}")
    arr = getattr(view, what)
    buf = io.BytesIO()
    if suffix == ".npy":
        np.save(buf, np.asarray(arr).astype(np.float32))
        return buf.getvalue()
    if what == "rgb":
        img = Image.fromarray(np.round(arr * 255).astype(np.uint8), "RGB")
    elif what == "depth":
        img = Image.fromarray(np.clip(np.round(arr * 1000), 0, 65535).astype(np.uint16))
    else:
        img = Image.fromarray(np.round(np.clip(arr, 0, 1) * 255).astype(np.uint8), "L")
    img.save(buf, format="PNG")
    return buf.getvalue()

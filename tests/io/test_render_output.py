"""io.render_output.encode_output: the bytes `cloudstudio render` writes, known answers per kind."""

from __future__ import annotations

import io
from types import SimpleNamespace

import numpy as np
import pytest
from cloudstudio.io.render_output import RENDER_OUTPUTS, encode_output
from PIL import Image


def _view():
    rgb = np.zeros((2, 3, 3), np.float32)
    rgb[0, 0] = [1.0, 0.5, 0.002]  # 255, round(127.5) = 128 (half to even), round(0.51) = 1
    depth = np.array([[0.0, 1.2345, 70.0], [0.0004, 0.0006, 2.0]], np.float32)
    acc = np.array([[0.0, 0.5, 1.2], [-0.1, 1.0, 0.25]], np.float32)
    return SimpleNamespace(rgb=rgb, depth=depth, accumulation=acc)


def _png(data: bytes) -> Image.Image:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return Image.open(io.BytesIO(data))


def test_png_encodings_known_answers() -> None:
    v = _view()
    rgb = _png(encode_output(v, "rgb", ".png"))
    assert rgb.mode == "RGB" and rgb.size == (3, 2)
    np.testing.assert_array_equal(np.asarray(rgb)[0, 0], [255, 128, 1])
    depth = _png(encode_output(v, "depth", ".png"))
    assert depth.mode in ("I;16", "I")
    # millimetres, rounded; 70 m is past 65.535 m and clips
    np.testing.assert_array_equal(np.asarray(depth), [[0, 1234, 65535], [0, 1, 2000]])
    acc = _png(encode_output(v, "accumulation", ".png"))
    assert acc.mode == "L"
    np.testing.assert_array_equal(np.asarray(acc), [[0, 128, 255], [0, 255, 64]])


def test_npy_is_the_raw_float32_array() -> None:
    v = _view()
    for what in RENDER_OUTPUTS:
        arr = np.load(io.BytesIO(encode_output(v, what, ".npy")))
        assert arr.dtype == np.float32
        np.testing.assert_array_equal(arr, getattr(v, what))
    with pytest.raises(ValueError, match="what must be one of"):
        encode_output(v, "normals", ".png")

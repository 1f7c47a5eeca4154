"""Untrusted files named by a dataset: confinement to the dataset's folders and image sanity.

A dataset file (transforms.json, a COLMAP model, LLFF's poses_bounds.npy) names the images and
point files it uses. Those names are untrusted input: `import` must never read or copy a file
outside the folders the user pointed at. :func:`confine` resolves a named path with
``os.path.realpath`` (every symlink followed, ``..`` removed) and refuses it unless the result
lies inside one of the allowed roots (themselves resolved the same way). :func:`check_image`
opens an image's header with PIL and refuses anything that is not a PNG / JPEG of a sane size
(0-byte files, text files, decompression bombs, 1x1 pixels). :func:`read_image` reads a file
once, with a size cap, and decodes those very bytes, so what is copied is what was checked.

All refusals are :class:`cloudstudio.io.errors.InputError` naming the dataset file, the frame
and the offending path. Thread affinity: pure functions, any thread.
"""

from __future__ import annotations

import io
import os
import stat
import warnings
from pathlib import Path
from typing import Iterable

from cloudstudio.io.errors import InputError

MIN_IMAGE_SIDE = 8                  # px; smaller frames cannot be trained on (1x1 was seen)
MAX_IMAGE_PIXELS = 100_000_000      # 100 MP; a bigger "photo" is a decompression bomb
MAX_IMAGE_BYTES = 512 * 1024 * 1024  # one image file, read whole into memory at import
IMAGE_FORMATS = ("PNG", "JPEG")     # what the loaders and the trainer read


def _where(source: Path | str | None, frame: int | str | None) -> str:
    parts = []
    if source is not None:
        parts.append(str(source))
    if frame is not None:
        parts.append(f"frame {frame}" if isinstance(frame, int) else str(frame))
    return ", ".join(parts) + ": " if parts else ""


def real_roots(roots: Iterable[Path | str]) -> list[Path]:
    """The allowed roots, resolved (symlinks followed), duplicates dropped, order kept."""
    out: list[Path] = []
    for r in roots:
        p = Path(os.path.realpath(os.path.expanduser(str(r))))
        if p not in out:
            out.append(p)
    return out


def is_inside(path: Path | str, root: Path | str) -> bool:
    """True when the already resolved `path` is `root` or lies below it (no realpath here)."""
    path, root = Path(path), Path(root)
    return path == root or root in path.parents


def confine(name: str | Path, base: Path, roots: Iterable[Path], source: Path | str | None = None,
            frame: int | str | None = None, what: str = "image") -> Path:
    """Resolve `name` (as a dataset writes it, relative to `base`) and require it inside `roots`.

    The real path (``..`` removed, every symlink followed) must lie inside one of the resolved
    `roots`; an absolute name, a ``..`` escape or a symlink leading out is refused. Returns the
    real path. Whether it exists is not checked here.
    """
    text = str(name)
    if "\x00" in text:
        raise InputError(f"{_where(source, frame)}the {what} path {text!r} contains a NUL byte.",
                         "Repair or re-export the dataset file.")
    return check_inside(Path(base) / os.path.expanduser(text) if text.startswith("~")
                        else Path(base) / text, roots, source, frame, what, text)


def check_inside(path: Path | str, roots: Iterable[Path], source: Path | str | None = None,
                 frame: int | str | None = None, what: str = "image", name: str | None = None) -> Path:
    """The real path of `path` if it lies inside one of `roots` (resolved), else InputError."""
    text = str(path) if name is None else name
    real = Path(os.path.realpath(path))
    allowed = real_roots(roots)
    if any(is_inside(real, r) for r in allowed):
        return real
    inside = ", ".join(f"'{r}'" for r in allowed)
    if os.path.isabs(text) or text.startswith("~"):
        why = "is an absolute path outside the dataset's folder"
    elif ".." in Path(text.replace("\\", "/")).parts:
        why = f"climbs out of the dataset's folder with '..' (to '{real}')"
    else:
        why = f"resolves through a symlink to '{real}', outside the dataset's folder"
    raise InputError(f"{_where(source, frame)}the {what} path {text!r} {why} ({inside}); it was "
                     "refused and nothing was read from it.",
                     "Keep every file a dataset names inside the dataset's folder (copy it there, "
                     "do not link to it), or pass --images with the folder that holds the images.")


def _open_checked(opener, label: str, where: str):
    """Run `opener()` (PIL open + header checks); every failure becomes InputError."""
    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            return opener()
    except Image.DecompressionBombError as exc:
        raise InputError(f"{where}the image {label} claims a decompressed size that is too big "
                         f"({exc}); it was refused as a decompression bomb.",
                         f"Use images of at most {MAX_IMAGE_PIXELS // 1_000_000} megapixels.") from None
    except UnidentifiedImageError:
        raise InputError(f"{where}{label} is not an image PIL can read (empty, text or damaged).",
                         "Replace it with the PNG or JPEG frame it should be.") from None
    except (OSError, ValueError, SyntaxError, EOFError) as exc:  # truncated / damaged streams
        raise InputError(f"{where}the image {label} cannot be decoded ({exc}).",
                         "Replace it with an intact PNG or JPEG file.") from None


def _check_header(im, label: str, where: str) -> tuple[int, int]:
    w, h = im.size
    if im.format not in IMAGE_FORMATS:
        raise InputError(f"{where}{label} is a {im.format} image; only PNG and JPEG frames are "
                         "read.", "Convert the images to PNG or JPEG.")
    if min(w, h) < MIN_IMAGE_SIDE:
        raise InputError(f"{where}the image {label} is {w}x{h} pixels, smaller than "
                         f"{MIN_IMAGE_SIDE}x{MIN_IMAGE_SIDE}.", "Use the full-size frames.")
    if w * h > MAX_IMAGE_PIXELS:
        raise InputError(f"{where}the image {label} is {w}x{h} pixels, more than "
                         f"{MAX_IMAGE_PIXELS // 1_000_000} megapixels.",
                         "Downscale the images (and their intrinsics) first.")
    return int(w), int(h)


def check_image(path: Path, source: Path | str | None = None,
                frame: int | str | None = None) -> tuple[int, int]:
    """(width, height) of a PNG / JPEG from its header; InputError for anything else.

    Refuses a missing or non-regular file, a 0-byte or text file, a format other than PNG/JPEG,
    sides below MIN_IMAGE_SIDE and more than MAX_IMAGE_PIXELS (PIL's decompression-bomb error
    included). Reads the header only (cheap); :func:`read_image` decodes the pixels.
    """
    from PIL import Image

    where, label = _where(source, frame), f"'{path}'"
    try:
        st = os.stat(path)
    except OSError as exc:
        raise InputError(f"{where}the image {label} cannot be read ({exc.strerror or exc}).",
                         "Check the image paths the dataset names.") from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{where}{label} is not a regular file.", "Name image files only.")
    if st.st_size == 0:
        raise InputError(f"{where}the image {label} is empty (0 bytes).",
                         "Replace it with the PNG or JPEG frame it should be.")

    def opener():
        with Image.open(path) as im:
            return _check_header(im, label, where)

    return _open_checked(opener, label, where)


def read_image(path: Path, source: Path | str | None = None,
               frame: int | str | None = None) -> tuple[bytes, tuple[int, int]]:
    """Read an image file once and fully decode those bytes: -> (bytes, (width, height)).

    The caller writes the returned bytes (not the file again), so a file swapped after the check
    cannot slip through. Truncated or corrupt pixel data raises InputError here.
    """
    from PIL import Image

    where, label = _where(source, frame), f"'{path}'"
    check_image(path, source, frame)
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_IMAGE_BYTES + 1)
    except OSError as exc:
        raise InputError(f"{where}the image {label} cannot be read ({exc.strerror or exc}).",
                         "Check the file's permissions.") from None
    if len(data) > MAX_IMAGE_BYTES:
        raise InputError(f"{where}the image {label} is larger than {MAX_IMAGE_BYTES >> 20} MB.",
                         "Use smaller images.")

    def opener():
        with Image.open(io.BytesIO(data)) as im:
            size = _check_header(im, label, where)
            if im.format == "JPEG":  # decode at 1/8 scale: every byte is still parsed
                im.draft(im.mode, (max(1, size[0] // 8), max(1, size[1] // 8)))
            im.load()
            return size

    return data, _open_checked(opener, label, where)

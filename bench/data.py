"""Where the shared real captures live (the data the tests and benches read in place).

One function, ``data_dir()``: ``$CLOUDSTUDIO_DATA`` when set, else the ``shared/data`` folder
beside the checkout (``<checkout>/../shared/data``; see its README for what each capture is).
Nothing is ever copied from it into the repository.
"""

from __future__ import annotations

import os
from pathlib import Path

DATA_ENV = "CLOUDSTUDIO_DATA"


def data_dir() -> Path:
    """The shared data folder: ``$CLOUDSTUDIO_DATA``, else ``shared/data`` beside the checkout.
    The folder may be missing (a clone without the data): callers skip or say so."""
    explicit = os.environ.get(DATA_ENV)
    if explicit:
        return Path(explicit).expanduser()
    return Path(__file__).resolve().parents[2] / "shared" / "data"

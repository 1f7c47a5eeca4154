"""Suite-wide settings.

The per-machine calibration (nerf/compute.py) is off for the suite (CLOUDSTUDIO_COMPUTE=fixed):
a test's numbers must not depend on what a timing on a loaded machine chose. Its own tests
(tests/nerf/test_compute.py) switch it back on with a private cache folder. Child processes
the tests start inherit both variables.

Shared test gear lives in tests/helpers/ (``from helpers.training import tiny_config``): this file
puts tests/ on sys.path, so no test executes another test file to reuse its helpers.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("CLOUDSTUDIO_COMPUTE", "fixed")
os.environ.setdefault("CLOUDSTUDIO_CACHE_DIR", tempfile.mkdtemp(prefix="cloudstudio-test-cache-"))

TESTS = str(Path(__file__).resolve().parent)
if TESTS not in sys.path:
    sys.path.insert(0, TESTS)

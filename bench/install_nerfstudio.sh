#!/usr/bin/env bash
# Install nerfstudio 1.1.5 into its OWN virtual environment, for `cloudstudio bench nerf --vs nerfstudio`.
#
# nerfstudio is never a dependency of cloudstudio: it lives in its own venv, by default `nsenv`
# beside the checkout (override with $CLOUDSTUDIO_NS_ENV or the first argument). The bench finds it
# the same way (bench/nerfstudio.py DEFAULT_ENV).
#
# - torch is pinned to 2.13.0 in the SAME pip command as nerfstudio (and in a constraints file),
#   so the resolver cannot pull a different (multi-GB CUDA) build; on this machine 2.13.0+cpu lies
#   on disk.
# - nerfacto's LPIPS metric (torchmetrics' LearnedPerceptualImagePatchSimilarity) downloads AlexNet
#   and LPIPS weights when the model is built; no hub is reachable here, so a sitecustomize.py in
#   the venv replaces that class with a stub that returns 0 (the bench computes PSNR itself and
#   never reads nerfstudio's LPIPS). The stub is active only inside this venv.
# - ns-train on this CPU needs `--machine.device-type cpu --pipeline.model.implementation torch`,
#   and ns-eval/ns-render need TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1 (its checkpoints pickle
#   classes, torch >= 2.6 loads weights_only by default); bench/nerfstudio.py passes those.
#
# Usage: bash bench/install_nerfstudio.sh [VENV]     (idempotent: re-running only checks)
set -euo pipefail

ENV_DIR="${1:-${CLOUDSTUDIO_NS_ENV:-$(cd "$(dirname "$0")/../.." && pwd)/nsenv}}"
PY="${PYTHON:-python3.11}"
command -v "$PY" >/dev/null 2>&1 || PY=python3

if [ ! -x "$ENV_DIR/bin/python" ]; then
    "$PY" -m venv "$ENV_DIR"
fi
"$ENV_DIR/bin/python" -m pip install --upgrade "pip<25.3" "setuptools<81" wheel

CONSTRAINTS="$ENV_DIR/cloudstudio-constraints.txt"
cat > "$CONSTRAINTS" <<'EOF'
torch==2.13.0
torchvision==0.28.0
EOF

PIP_CONSTRAINT="$CONSTRAINTS" "$ENV_DIR/bin/python" -m pip install \
    "torch==2.13.0" "torchvision==0.28.0" "nerfstudio==1.1.5"

SITE="$("$ENV_DIR/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
cat > "$SITE/sitecustomize.py" <<'PYEOF'
"""Shims for cloudstudio's nerfstudio bench venv (written by cloudstudio's bench/install_nerfstudio.sh).

1. torchmetrics' LPIPS is replaced by a stub that returns 0: its AlexNet/LPIPS weights would be
   downloaded when nerfacto is built, and no hub is reachable. The bench never reads LPIPS.
2. PyPI's torchvision 0.28.0 (the release made for torch 2.13) is linked against torch's CUDA
   libraries, so with torch 2.13.0+cpu its C++ ops (nms, roi_align, ...) do not load, and its
   _meta_registrations then fails on register_fake("torchvision::nms"). The two op schemas that
   registration needs are defined first (no kernels), so torchvision's Python parts import;
   nerfacto uses none of its ops.
The hooks fire only when those modules are imported, so other programs pay nothing."""
import importlib.abc
import importlib.machinery
import sys

_KEEP = []  # a torch.library.Library drops its definitions when it is garbage-collected


def _lpips_stub(module):
    import torch

    class LearnedPerceptualImagePatchSimilarity(torch.nn.Module):
        """Stub: LPIPS is not measured in this environment (weights cannot be downloaded)."""

        def __init__(self, *args, **kwargs):
            super().__init__()

        def forward(self, img1, img2):
            return torch.zeros((), device=img1.device)

    module.LearnedPerceptualImagePatchSimilarity = LearnedPerceptualImagePatchSimilarity


def _torchvision_schemas(module):
    import torch
    import torchvision.extension

    if torchvision.extension._has_ops():
        return
    lib = torch.library.Library("torchvision", "FRAGMENT")
    for op in ("nms", "qnms"):
        lib.define(f"{op}(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    _KEEP.append(lib)


_BEFORE = {"torchvision._meta_registrations": _torchvision_schemas}
_AFTER = {"torchmetrics.image.lpip": _lpips_stub}


class _Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name not in _BEFORE and name not in _AFTER:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is None or spec.loader is None:
            return spec
        original = spec.loader.exec_module

        def exec_module(module):
            if name in _BEFORE:
                _BEFORE[name](module)
            original(module)
            if name in _AFTER:
                _AFTER[name](module)

        spec.loader.exec_module = exec_module
        return spec


sys.meta_path.insert(0, _Finder())
PYEOF

# Check: versions, the stub, and that the CLI entry points exist.
"$ENV_DIR/bin/python" - <<'EOF'
import importlib.metadata as md
import torch
from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity as L
print("nerfstudio", md.version("nerfstudio"), "torch", torch.__version__)
assert float(L(normalize=True)(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8))) == 0.0
print("LPIPS stub active")
from nerfstudio.models.nerfacto import NerfactoModelConfig  # imports torchvision through the shim
print("nerfstudio's nerfacto imports")
EOF
test -x "$ENV_DIR/bin/ns-train" && test -x "$ENV_DIR/bin/ns-render" && echo "ns-train/ns-render in $ENV_DIR/bin"

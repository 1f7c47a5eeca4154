"""Trainer checkpoints in PROJECT/model/: tensors as a state dict, configuration as JSON.

Files (every write atomic: temp file + fsync + rename, ``cloudstudio.io.atomic``):
  config.json      the TrainConfig (which embeds the NerfactoConfig) as JSON, for people and tools;
  checkpoint.pt    ``torch.save`` of a dict holding only tensors, numbers, strings, lists and dicts
                   (loadable with ``torch.load(weights_only=True)``: no class is ever pickled);
  checkpoint.json  a summary of the latest checkpoint (step, seconds, PSNR, frame) for the CLI/editor.
checkpoint.pt is self-contained (it carries the config JSON and the capture -> model similarity),
so a reader never pairs a checkpoint with a config from another run.

Keys of checkpoint.pt: format (int), config_json (str), step (int), train_seconds (float),
num_images (int), to_model (4x4 list, capture -> model similarity), model (state dict),
optimizers / schedulers ({group name: state dict}), rng ({name: uint8 generator state}),
trainer (dict of the trainer's plateau/non-finite counters and its eval history), error_map
(None, or nerf.pixel_sampler.ErrorMap.state_dict() when pixel sampling is "error"; absent in
older checkpoints).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

from cloudstudio.io.atomic import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
)
from cloudstudio.io.errors import ProjectError

FORMAT = 1
CONFIG_NAME = "config.json"
CHECKPOINT_NAME = "checkpoint.pt"
SUMMARY_NAME = "checkpoint.json"


def save_checkpoint(model_dir: Path | str, state: dict[str, Any], summary: dict[str, Any] | None = None) -> Path:
    """Write ``state`` (see module docstring) to model_dir/checkpoint.pt atomically; returns its path."""
    import torch

    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(dict(state, format=FORMAT), buf)
    path = model_dir / CHECKPOINT_NAME
    atomic_write_bytes(path, buf.getvalue())
    if summary is not None:
        atomic_write_json(model_dir / SUMMARY_NAME, summary)
    return path


def write_config(model_dir: Path | str, config_json: str) -> None:
    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(model_dir / CONFIG_NAME, config_json)


def has_checkpoint(model_dir: Path | str) -> bool:
    return (Path(model_dir) / CHECKPOINT_NAME).is_file()


def load_checkpoint(model_dir: Path | str, map_location: str = "cpu") -> dict[str, Any]:
    """The state dict of model_dir/checkpoint.pt, loaded with weights_only=True."""
    path = Path(model_dir) / CHECKPOINT_NAME
    if not path.is_file():
        raise ProjectError(f"There is no trained model in '{model_dir}' ({path.name} is missing).",
                           "Run `cloudstudio train` on the project first.")
    return load_state_file(path, map_location)


def save_state_file(path: Path | str, state: dict[str, Any]) -> Path:
    """``torch.save`` of ``state`` (tensors, numbers, strings, lists, dicts) to ``path``,
    atomically; the training process's model snapshots (nerf.train_process) use it."""
    import torch

    buf = io.BytesIO()
    torch.save(dict(state, format=FORMAT), buf)
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def load_state_file(path: Path | str, map_location: str = "cpu") -> dict[str, Any]:
    """A state file written by ``save_state_file`` / ``save_checkpoint``, loaded with
    weights_only=True (no class is ever unpickled)."""
    import torch

    from cloudstudio.io.file_schemas import check_checkpoint_state

    path = Path(path)
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several unrelated types for a damaged file
        raise ProjectError(f"The model checkpoint '{path}' is damaged ({str(exc)[:300]}).",
                           "Delete the project's model folder and train again.") from exc
    check_checkpoint_state(state, path, FORMAT)  # keys and types (io.file_schemas.CheckpointMeta)
    return state


def read_summary(model_dir: Path | str) -> dict[str, Any] | None:
    """checkpoint.json, checked (io.file_schemas.CheckpointSummary); None when there is none."""
    from cloudstudio.io.file_schemas import MODEL_FIX, parse_summary, read_json

    path = Path(model_dir) / SUMMARY_NAME
    if not path.is_file():
        return None
    return parse_summary(read_json(path, "checkpoint summary", MODEL_FIX), path)

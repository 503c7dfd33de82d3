"""Checkpoint files: safetensors tensors plus JSON metadata; no pickle anywhere.

A checkpoint holds the policy's ``state_dict`` and, under the metadata key ``sb3_decil``, a
JSON document with the policy class, its constructor arguments, the spaces, the format version
and the package version. Saves are atomic: the new file is written beside the target and then
renamed over it, so a crash mid-save leaves the previous file intact.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
from gymnasium import spaces
from safetensors import SafetensorError, safe_open
from safetensors.torch import save as save_tensors_to_bytes

from sb3_decil.errors import CheckpointError, SpaceMismatchError
from sb3_decil.version import __version__

FORMAT_VERSION = 1
METADATA_KEY = "sb3_decil"


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any]) -> None:
    """Call ``write(handle)`` on a temp file in the target folder, fsync, then rename it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Not tempfile.mkstemp: it creates the file with mode 0600, which os.replace would keep.
    # Mode 0o666 lets the umask apply, as for a plain open(path, "wb").
    temp_name = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp"
    descriptor = os.open(
        temp_name, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666
    )
    try:
        with os.fdopen(descriptor, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temp_name, path)
    except BaseException:
        Path(temp_name).unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------------- spaces as JSON
def space_to_json(space: spaces.Space) -> dict[str, Any]:
    """Describe a Box space as JSON (bounds as lists; inf is written as JSON Infinity)."""
    if not isinstance(space, spaces.Box):
        raise SpaceMismatchError(f"only Box spaces can be saved, got {space}")
    return {
        "type": "Box",
        "shape": list(space.shape),
        "dtype": str(space.dtype),
        "low": space.low.astype(np.float64).reshape(-1).tolist(),
        "high": space.high.astype(np.float64).reshape(-1).tolist(),
    }


def space_from_json(description: dict[str, Any]) -> spaces.Box:
    """Inverse of :func:`space_to_json`."""
    if description.get("type") != "Box":
        raise CheckpointError(f"unsupported space description {description.get('type')!r}")
    shape = tuple(description["shape"])
    dtype = np.dtype(description["dtype"])
    low = np.asarray(description["low"], dtype=np.float64).reshape(shape).astype(dtype)
    high = np.asarray(description["high"], dtype=np.float64).reshape(shape).astype(dtype)
    return spaces.Box(low=low, high=high, shape=shape, dtype=dtype)


def spaces_equal(a: spaces.Space, b: spaces.Space) -> bool:
    """True when two Box spaces have the same shape and bounds (dtype float32/64 ignored)."""
    return (
        isinstance(a, spaces.Box)
        and isinstance(b, spaces.Box)
        and a.shape == b.shape
        and np.array_equal(a.low.astype(np.float64), b.low.astype(np.float64))
        and np.array_equal(a.high.astype(np.float64), b.high.astype(np.float64))
    )


def check_spaces_match(
    observation_space: spaces.Space,
    action_space: spaces.Space,
    env_observation_space: spaces.Space,
    env_action_space: spaces.Space,
    what: str = "the environment",
) -> None:
    """Raise :class:`SpaceMismatchError` naming the space that differs."""
    for name, ours, theirs in (
        ("observation", observation_space, env_observation_space),
        ("action", action_space, env_action_space),
    ):
        if not spaces_equal(ours, theirs):
            raise SpaceMismatchError(f"policy {name} space {ours} does not match {what}'s {theirs}")


# ---------------------------------------------------------------------- files
def write_checkpoint(
    path: str | os.PathLike, tensors: dict[str, torch.Tensor], header: dict[str, Any]
) -> None:
    """Atomically write ``tensors`` and ``header`` (JSON-able) to ``path``."""
    header = {"format_version": FORMAT_VERSION, "package_version": __version__, **header}
    contiguous = {name: tensor.detach().cpu().contiguous() for name, tensor in tensors.items()}
    payload = save_tensors_to_bytes(contiguous, metadata={METADATA_KEY: json.dumps(header)})
    atomic_write(path, lambda handle: handle.write(payload))


def read_checkpoint(
    path: str | os.PathLike, device: torch.device | str = "cpu"
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read ``(tensors, header)``; raise :class:`CheckpointError` for anything not ours."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        with safe_open(str(path), framework="pt", device=str(device)) as handle:
            metadata = handle.metadata() or {}
            if METADATA_KEY not in metadata:
                raise CheckpointError(
                    f"{path} is a safetensors file but not an sb3_decil checkpoint"
                )
            header = json.loads(metadata[METADATA_KEY])
            if not isinstance(header, dict):
                raise CheckpointError(f"{path} has sb3_decil metadata that is not a JSON object")
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118
    except CheckpointError:
        raise
    except (SafetensorError, OSError, ValueError, RuntimeError) as error:
        raise CheckpointError(
            f"{path} is not a readable sb3_decil checkpoint (corrupt, truncated or another format): {error}"
        ) from error
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format version {version}; this sb3_decil ({__version__}) reads "
            f"version {FORMAT_VERSION}"
        )
    return tensors, header

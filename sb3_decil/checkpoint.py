"""Checkpoint files: safetensors tensors plus JSON metadata; no pickle anywhere.

A checkpoint holds the policy's ``state_dict`` and, under the metadata key ``sb3_decil``, a
JSON document with the policy class, its constructor arguments, the spaces, the format version
and the package version. Saves are atomic: the new file is written beside the target and then
renamed over it, so a crash mid-save leaves the previous file intact.
"""

from __future__ import annotations

import glob
import hashlib
import json
import math
import os
import secrets
import time
import zipfile
from collections.abc import Callable, Collection
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
from gymnasium import spaces
from safetensors import SafetensorError, safe_open
from safetensors.torch import save as save_tensors_to_bytes

from sb3_decil.errors import CheckpointError, SaveError, SpaceMismatchError
from sb3_decil.version import __version__

FORMAT_VERSION = 1
METADATA_KEY = "sb3_decil"


STALE_TEMP_SECONDS = 3600
"""A leftover temp file of a killed save is removed by the next save of the same target when
its writer process is gone or it is older than this."""


def _temp_files(path: Path) -> list[Path]:
    return list(path.parent.glob(f".{glob.escape(path.name)}.*.tmp"))


def _remove_stale_temp_files(path: Path) -> None:
    """Delete temp files of earlier saves of ``path`` whose writer died (pid gone) or that are
    older than :data:`STALE_TEMP_SECONDS`; a concurrent live save keeps its file."""
    for temp in _temp_files(path):
        parts = temp.name[len(path.name) + 2 : -len(".tmp")].split(".")
        pid = int(parts[0]) if len(parts) == 2 and parts[0].isdigit() else None
        try:
            old = time.time() - temp.stat().st_mtime > STALE_TEMP_SECONDS
            if old or pid is None or not _process_alive(pid):
                temp.unlink()
        except OSError:
            continue  # removed meanwhile, or not ours to remove


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # exists, owned by someone else
    return True


def as_path(path: Any, what: str = "path") -> Path:
    """``path`` (a str or os.PathLike) as a Path; :class:`TypeError` naming ``what`` otherwise."""
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"{what} must be a str or os.PathLike, got {type(path).__name__}")
    return Path(path)


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any]) -> None:
    """Call ``write(handle)`` on a temp file in the target folder, fsync, then rename it.

    A missing parent folder is created. A symlink is written through (its target is replaced,
    the link stays). Temp files left by killed earlier saves of the same target are removed.
    OS failures raise :class:`SaveError` naming ``path``; the previous file is then intact.
    """
    path = as_path(path)
    if path.is_symlink():
        path = Path(os.path.realpath(path))
    if path.is_dir():
        raise SaveError(f"cannot save to {path}: it is a folder")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale_temp_files(path)
        # Not tempfile.mkstemp: it creates the file with mode 0600, which os.replace would keep.
        # Mode 0o666 lets the umask apply, as for a plain open(path, "wb").
        temp_name = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(8)}.tmp"
        descriptor = os.open(
            temp_name, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666
        )
    except OSError as error:
        raise SaveError(f"cannot save to {path}: {error.strerror or error}") from error
    try:
        with os.fdopen(descriptor, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temp_name, path)
    except BaseException as error:
        Path(temp_name).unlink(missing_ok=True)
        if isinstance(error, OSError) and not isinstance(error, SaveError):
            raise SaveError(f"cannot save to {path}: {error.strerror or error}") from error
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


MAX_SPACE_SIZE = 1_000_000
"""Largest number of elements a stored space may declare."""
SPACE_DTYPES = ("float32", "float64")


def space_from_json(description: Any) -> spaces.Box:
    """Inverse of :func:`space_to_json`; :class:`CheckpointError` for anything that is not a
    float Box of at most :data:`MAX_SPACE_SIZE` elements with numeric bounds low <= high."""
    if not isinstance(description, dict):
        raise CheckpointError(f"a space must be a JSON object, got {_short(description)}")
    if description.get("type") != "Box":
        raise CheckpointError(f"unsupported space description {_short(description.get('type'))}")
    shape = description.get("shape")
    if (
        not isinstance(shape, list)
        or not 1 <= len(shape) <= 8
        or not all(type(n) is int and n >= 1 for n in shape)
        or math.prod(shape) > MAX_SPACE_SIZE
    ):
        raise CheckpointError(
            f"space shape must be a short list of positive ints, got {_short(shape)}"
        )
    if description.get("dtype") not in SPACE_DTYPES:
        raise CheckpointError(
            f"space dtype must be one of {SPACE_DTYPES}, got {_short(description.get('dtype'))}"
        )
    bounds = []
    for name in ("low", "high"):
        values = description.get(name)
        if (
            not isinstance(values, list)
            or len(values) != math.prod(shape)
            or not all(type(v) in (int, float) for v in values)
            or any(math.isnan(v) for v in values)
        ):
            raise CheckpointError(
                f"space {name} must be a list of {math.prod(shape)} numbers, got {_short(values)}"
            )
        bounds.append(np.asarray(values, dtype=np.float64).reshape(shape))
    low, high = bounds
    if np.any(low > high):
        raise CheckpointError("space has low > high in some dim")
    dtype = np.dtype(description["dtype"])
    return spaces.Box(
        low=low.astype(dtype), high=high.astype(dtype), shape=tuple(shape), dtype=dtype
    )


def _short(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters (error messages stay one short line)."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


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
MAX_TENSORS = 4096
"""Most tensor entries a checkpoint may hold (a policy has a few dozen)."""
MAX_HEADER_BYTES = 1_000_000
"""Largest JSON metadata document accepted."""


def tensor_checksum(tensors: dict[str, torch.Tensor]) -> str:
    """sha256 over every tensor's name, dtype, shape and bytes, in name order."""
    digest = hashlib.sha256()
    for name in sorted(tensors):
        tensor = tensors[name].detach().cpu().contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(
            tensor.view(-1).view(torch.uint8).numpy().tobytes() if tensor.numel() else b""
        )
    return digest.hexdigest()


def non_finite_entry(
    tensors: dict[str, torch.Tensor], may_be_infinite: Collection[str] = ()
) -> str | None:
    """The name of the first float tensor holding NaN, or inf outside ``may_be_infinite``
    (entries such as unset bounds); None when every tensor is acceptable."""
    for name, tensor in tensors.items():
        if not tensor.is_floating_point():
            continue
        if bool(torch.isnan(tensor).any()) or (
            name not in may_be_infinite and not bool(torch.isfinite(tensor).all())
        ):
            return name
    return None


def write_checkpoint(
    path: str | os.PathLike,
    tensors: dict[str, torch.Tensor],
    header: dict[str, Any],
    may_be_infinite: Collection[str] = (),
) -> None:
    """Atomically write ``tensors`` and ``header`` (JSON-able) to ``path``, with a checksum of
    the tensors in the header. :class:`SaveError`, before anything is written, when a tensor
    holds NaN, or inf outside ``may_be_infinite`` (what :func:`read_tensors` refuses)."""
    bad = non_finite_entry(tensors, may_be_infinite)
    if bad is not None:
        raise SaveError(
            f"cannot save to {path}: {bad!r} holds NaN or inf (did training diverge?); "
            "nothing was written"
        )
    contiguous = {name: tensor.detach().cpu().contiguous() for name, tensor in tensors.items()}
    header = {
        "format_version": FORMAT_VERSION,
        "package_version": __version__,
        **header,
        "tensor_sha256": tensor_checksum(contiguous),
    }
    payload = save_tensors_to_bytes(contiguous, metadata={METADATA_KEY: json.dumps(header)})
    atomic_write(path, lambda handle: handle.write(payload))


TensorLayout = dict[str, tuple[tuple[int, ...], str]]
"""Tensor name -> (shape, dtype name) as declared in a file, read without loading any tensor."""


def starts_like_safetensors(path: str | os.PathLike) -> bool:
    """Whether the file at ``path`` begins as a safetensors file (what policies' ``save``
    writes): an 8-byte little-endian header length, then the header's JSON object."""
    try:
        with open(path, "rb") as handle:
            head = handle.read(9)
    except OSError:
        return False
    return len(head) == 9 and head[8:] == b"{" and int.from_bytes(head[:8], "little") > 1


def _unreadable(path: Path, error: Exception) -> CheckpointError:
    if zipfile.is_zipfile(path):
        return CheckpointError(
            f"{path} is not a readable sb3_decil checkpoint: it is a zip archive (demos from "
            "Demos.save, or a torch.save file?), not the safetensors file a policy's save writes"
        )
    return CheckpointError(
        f"{path} is not a readable sb3_decil checkpoint (corrupt, truncated or another format): "
        f"{_short(str(error), 200)}"
    )


def read_header(path: str | os.PathLike) -> tuple[dict[str, Any], TensorLayout]:
    """``(header, layout)`` of a checkpoint, loading no tensor: the JSON metadata (format version
    checked) and every tensor's declared shape and dtype. :class:`CheckpointError` otherwise."""
    path = as_path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as handle:
            metadata = handle.metadata() or {}
            names = list(handle.keys())  # noqa: SIM118
            if len(names) > MAX_TENSORS:
                raise CheckpointError(
                    f"{path} declares {len(names)} tensors (at most {MAX_TENSORS})"
                )
            layout = {}
            for name in names:
                view = handle.get_slice(name)
                layout[name] = (tuple(view.get_shape()), str(view.get_dtype()))
    except CheckpointError:
        raise
    except (SafetensorError, OSError, ValueError, RuntimeError, TypeError) as error:
        raise _unreadable(path, error) from error
    if METADATA_KEY not in metadata:
        raise CheckpointError(f"{path} is a safetensors file but not an sb3_decil checkpoint")
    text = metadata[METADATA_KEY]
    if len(text) > MAX_HEADER_BYTES:
        raise CheckpointError(
            f"{path} has {len(text)} bytes of metadata (at most {MAX_HEADER_BYTES})"
        )
    try:
        header = json.loads(text)
    except ValueError as error:
        raise _unreadable(path, error) from error
    if not isinstance(header, dict):
        raise CheckpointError(f"{path} has sb3_decil metadata that is not a JSON object")
    version = header.get("format_version")
    if type(version) is not int or version != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format version {_short(version)}"
            f"{' (not an integer)' if type(version) is not int else ''}; this sb3_decil "
            f"({__version__}) reads version {FORMAT_VERSION}"
        )
    return header, layout


def read_tensors(
    path: str | os.PathLike,
    header: dict[str, Any],
    device: torch.device | str = "cpu",
    may_be_infinite: Collection[str] = (),
) -> dict[str, torch.Tensor]:
    """Every tensor of ``path``; verified against the header's checksum when it has one (files
    written before 0.2 have none) and refused when a float tensor holds NaN, or inf outside
    ``may_be_infinite``."""
    path = as_path(path)
    try:
        with safe_open(str(path), framework="pt", device="cpu") as handle:
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118
    except (SafetensorError, OSError, ValueError, RuntimeError) as error:
        raise _unreadable(path, error) from error
    expected = header.get("tensor_sha256")
    if expected is not None and expected != tensor_checksum(tensors):
        raise CheckpointError(f"{path} is corrupt: its tensors do not match their checksum")
    bad = non_finite_entry(tensors, may_be_infinite)
    if bad is not None:
        raise CheckpointError(f"{path} holds non-finite values (NaN or inf) in {bad!r}")
    return {name: tensor.to(device) for name, tensor in tensors.items()}


def read_checkpoint(
    path: str | os.PathLike,
    device: torch.device | str = "cpu",
    may_be_infinite: Collection[str] = (),
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """``(tensors, header)`` of a checkpoint (:func:`read_header`, then :func:`read_tensors`)."""
    header, _ = read_header(path)
    return read_tensors(path, header, device, may_be_infinite), header

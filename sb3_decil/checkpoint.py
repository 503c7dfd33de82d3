"""Checkpoint files: safetensors tensors plus JSON metadata; no pickle anywhere.

A checkpoint holds the policy's ``state_dict`` and, under the metadata key ``sb3_decil``, a
JSON document with the policy class, its constructor arguments, the spaces (as
:mod:`sb3_decil.spaces` describes them), the format version, the package version, a checksum
of the tensors and one of the metadata (format 2: both required; format-1 files, written before
the metadata checksum, are read with their tensor checksum alone). Files are written with :func:`sb3_decil.files.atomic_write`, so a crash mid-save
leaves the previous file intact.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from collections.abc import Collection
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save as save_tensors_to_bytes

from sb3_decil.errors import CheckpointError, SaveError, short_repr
from sb3_decil.files import as_path, atomic_write
from sb3_decil.version import __version__

FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
"""The format versions :func:`read_header` reads (1: no metadata checksum)."""
METADATA_KEY = "sb3_decil"
CHECKSUM_KEY = "sha256"
"""The metadata entry holding :func:`metadata_checksum` (format 2)."""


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


def metadata_checksum(header: dict[str, Any]) -> str:
    """sha256 over the metadata document (``tensor_sha256`` included, ``sha256`` itself left
    out) as canonical JSON: sorted keys, no spaces."""
    fields = {key: value for key, value in header.items() if key != CHECKSUM_KEY}
    text = json.dumps(fields, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode()).hexdigest()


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
    header[CHECKSUM_KEY] = metadata_checksum(header)
    payload = save_tensors_to_bytes(contiguous, metadata={METADATA_KEY: json.dumps(header)})
    atomic_write(path, lambda handle: handle.write(payload))


TensorLayout = dict[str, tuple[tuple[int, ...], str]]
"""Tensor name -> (shape, dtype name) as declared in a file, read without loading any tensor."""

SAFETENSORS_DTYPES = {
    torch.float32: "F32",
    torch.float64: "F64",
    torch.float16: "F16",
    torch.bfloat16: "BF16",
    torch.bool: "BOOL",
    torch.int64: "I64",
    torch.int32: "I32",
    torch.uint8: "U8",
}
"""torch dtypes as a safetensors header (and so :data:`TensorLayout`) names them."""


def _unreadable(path: Path, error: Exception) -> CheckpointError:
    if zipfile.is_zipfile(path):
        return CheckpointError(
            f"{path} is not a readable sb3_decil checkpoint: it is a zip archive (demos from "
            "Demos.save, or a torch.save file?), not the safetensors file a policy's save writes"
        )
    return CheckpointError(
        f"{path} is not a readable sb3_decil checkpoint (corrupt, truncated or another format): "
        f"{short_repr(str(error), 200)}"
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
    if type(version) is not int or version not in READABLE_VERSIONS:
        raise CheckpointError(
            f"{path} has checkpoint format version {short_repr(version)}"
            f"{' (not an integer)' if type(version) is not int else ''}; this sb3_decil "
            f"({__version__}) reads version {FORMAT_VERSION} (and the older 1)"
        )
    _check_metadata_checksum(path, header, version)
    return header, layout


def _check_metadata_checksum(path: Path, header: dict[str, Any], version: int) -> None:
    """Format 2: both checksums present and the metadata's matching (nothing in it, bounds or
    settings, changed since the save). Format 1 predates them: one claiming a metadata checksum
    is a format-2 file whose version was altered."""
    if version == 1:
        if CHECKSUM_KEY in header:
            raise CheckpointError(
                f"{path} is corrupt: a format-1 file cannot carry a metadata checksum"
            )
        return
    for key in ("tensor_sha256", CHECKSUM_KEY):
        if not isinstance(header.get(key), str):
            raise CheckpointError(f"{path} is corrupt: its metadata has no {key!r} checksum")
    if header[CHECKSUM_KEY] != metadata_checksum(header):
        raise CheckpointError(f"{path} is corrupt: its metadata does not match its checksum")


def read_tensors(
    path: str | os.PathLike,
    header: dict[str, Any],
    device: torch.device | str = "cpu",
    may_be_infinite: Collection[str] = (),
) -> dict[str, torch.Tensor]:
    """Every tensor of ``path``; verified against the header's tensor checksum (format 2 always
    has one, format-1 files written before 0.2 have none) and refused when a float tensor holds NaN, or inf outside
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

"""Checkpoint files: safetensors tensors plus JSON metadata; no pickle anywhere.

A checkpoint holds the policy's ``state_dict`` and, under the metadata key ``sb3_decil``, a
JSON document with the policy class, its constructor arguments, the spaces (as
:mod:`sb3_decil.spaces` describes them), the format version, the package version, a checksum
of the tensors and one of the metadata (format 2: both required; format-1 files, written before
the metadata checksum, are read with their tensor checksum alone). Files are written with
:func:`sb3_decil.files.atomic_write`, so a crash mid-save leaves the previous file intact, and
read by :class:`CheckpointFile`: one open file, every read bounded before it is made (limits
below), nothing but JSON parsed.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save as save_tensors_to_bytes

from sb3_decil.errors import CheckpointError, SaveError, short_repr
from sb3_decil.files import UnreadableFileError, as_path, atomic_write, open_regular_file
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
        if tensor.numel():  # the bytes as a view, not a copy
            digest.update(tensor.view(-1).view(torch.uint8).numpy().data)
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
        if _any_where(tensor, torch.isnan) or (
            name not in may_be_infinite and _any_where(tensor, torch.isinf)
        ):
            return name
    return None


CHECK_CHUNK = 1 << 20
"""Elements per pass of :func:`non_finite_entry` (its temporaries stay a few MB whatever the
tensor's size, so checking a loaded file costs no memory in proportion to it)."""


def _any_where(tensor: torch.Tensor, test: Callable[[torch.Tensor], torch.Tensor]) -> bool:
    flat = tensor.detach().reshape(-1)
    return any(
        bool(test(flat[start : start + CHECK_CHUNK]).any())
        for start in range(0, flat.numel(), CHECK_CHUNK)
    )


def write_checkpoint(
    path: str | os.PathLike,
    tensors: dict[str, torch.Tensor],
    header: dict[str, Any],
    may_be_infinite: Collection[str] = (),
) -> None:
    """Atomically write ``tensors`` and ``header`` (JSON-able) to ``path``, with a checksum of
    the tensors in the header. :class:`~sb3_decil.errors.SaveError`, before anything is
    written, when a tensor holds NaN, or inf outside ``may_be_infinite`` (what
    :meth:`CheckpointFile.read_tensors` refuses)."""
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
DTYPES_BY_NAME = {name: dtype for dtype, name in SAFETENSORS_DTYPES.items()}

MAX_FILE_HEADER_BYTES = 4 * MAX_HEADER_BYTES
"""Largest safetensors header (tensor entries and every metadata string, JSON-escaped) read."""
MAX_KEY_LENGTH = 256
"""Longest name of a tensor, a metadata entry, or a key anywhere in the metadata document."""
MAX_METADATA_DEPTH = 32
"""Deepest nesting of JSON objects and lists in the metadata document (checkpoints use 3)."""
MAX_TENSOR_DIMS = 8
"""Most dims a tensor may declare."""


def looks_like_onnx(head: bytes) -> bool:
    """Whether a file's first bytes begin an ONNX model as exports write it: field 1
    (``ir_version``, a one-byte varint), then a length-delimited field (``producer_name``...)."""
    return len(head) >= 3 and head[0] == 0x08 and head[1] < 0x80 and head[2] & 0x07 == 2


def _unreadable(path: Path, reason: Any, head: bytes = b"") -> CheckpointError:
    if head.startswith(b"PK\x03\x04"):
        return CheckpointError(
            f"{path} is not a readable sb3_decil checkpoint: it is a zip archive (an SB3 model's "
            "save, which SB3's PPO.load / SAC.load reads; demos from Demos.save; or a torch.save "
            "file?), not the safetensors file a policy's save writes"
        )
    if looks_like_onnx(head):
        return CheckpointError(
            f"{path} is not a readable sb3_decil checkpoint: it looks like an ONNX model (what "
            "policy.export_onnx writes); run an export with sb3_decil.deploy.OnnxPolicy(path)"
        )
    return CheckpointError(
        f"{path} is not a readable sb3_decil checkpoint (corrupt, truncated or another format): "
        f"{short_repr(str(reason), 200)}"
    )


def _parse_json(text: str | bytes) -> Any:
    """``json.loads`` with every failure (syntax, nesting too deep for the parser, a number
    beyond int's digit limit) as ``ValueError``."""
    try:
        return json.loads(text)
    except RecursionError:
        raise ValueError("JSON nested too deeply") from None


def _document_problem(document: Any) -> str | None:
    """Why a parsed metadata document breaks :data:`MAX_METADATA_DEPTH` or
    :data:`MAX_KEY_LENGTH` (walked without recursion), or None."""
    pending = [(document, 1)]
    while pending:
        value, depth = pending.pop()
        if isinstance(value, dict | list) and depth > MAX_METADATA_DEPTH:
            return f"it nests deeper than {MAX_METADATA_DEPTH} levels"
        if isinstance(value, dict):
            for key, item in value.items():
                if len(key) > MAX_KEY_LENGTH:
                    return f"it has a key of {len(key)} characters (at most {MAX_KEY_LENGTH})"
                pending.append((item, depth + 1))
        elif isinstance(value, list):
            pending.extend((item, depth + 1) for item in value)
    return None


def _read_exactly(handle: io.FileIO, offset: int, target: memoryview) -> bool:
    """Fill ``target`` with the bytes at ``offset``; False when the file ends first."""
    handle.seek(offset)
    filled = 0
    while filled < len(target):
        count = handle.readinto(target[filled:])
        if not count:
            return False
        filled += count
    return True


def _tensor_entries(path: Path, entries: dict[str, Any], data_size: int) -> dict[str, tuple]:
    """Name -> (shape, dtype name, start, end) of a safetensors header's tensor entries, checked
    as the format requires: known dtypes, sizes that match the shapes, and data offsets that
    tile the data section exactly (no gap, overlap or byte outside it)."""
    if len(entries) > MAX_TENSORS:
        raise CheckpointError(f"{path} declares {len(entries)} tensors (at most {MAX_TENSORS})")
    parsed = {}
    for name, entry in entries.items():
        if len(name) > MAX_KEY_LENGTH:
            raise _unreadable(path, f"a tensor name of {len(name)} characters")
        if not isinstance(entry, dict):
            raise _unreadable(path, f"tensor {short_repr(name)} is not described by an object")
        dtype, shape, offsets = entry.get("dtype"), entry.get("shape"), entry.get("data_offsets")
        if (
            dtype not in DTYPES_BY_NAME
            or not isinstance(shape, list)
            or len(shape) > MAX_TENSOR_DIMS
            or not all(type(n) is int and 0 <= n < 2**48 for n in shape)
            or not isinstance(offsets, list)
            or len(offsets) != 2
            or not all(type(n) is int and 0 <= n <= data_size for n in offsets)
        ):
            raise _unreadable(path, f"tensor {short_repr(name)} has an invalid entry")
        size = math.prod(shape) * DTYPES_BY_NAME[dtype].itemsize
        if offsets[1] - offsets[0] != size:
            span = offsets[1] - offsets[0]
            raise _unreadable(path, f"tensor {short_repr(name)} needs {size} bytes, spans {span}")
        parsed[name] = (tuple(shape), dtype, offsets[0], offsets[1])
    position = 0
    for _, _, start, end in sorted(parsed.values(), key=lambda item: (item[2], item[3])):
        if start != position:
            raise _unreadable(path, "tensor data offsets leave a gap or overlap")
        position = end
    if position != data_size:
        raise _unreadable(path, f"the tensors span {position} bytes, the file holds {data_size}")
    return parsed


class CheckpointFile:
    """One checkpoint file, opened once: the header is read and checked on opening, the tensors
    later (:meth:`read_into`) from the same open file, so a save that replaces the file
    meanwhile cannot mix two versions. A context manager (closes the file).

    Every read is bounded before it is made: a FIFO, device or socket is refused unopened, the
    header is at most :data:`MAX_FILE_HEADER_BYTES`, and the declared tensors must tile the
    rest of the file exactly, so reading them costs no more memory than the file's size.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = path = as_path(path)
        try:
            self._handle = open_regular_file(path)
        except UnreadableFileError as error:
            if error.missing:
                raise CheckpointError(f"no checkpoint at {path}") from None
            raise CheckpointError(f"cannot read {path} as a checkpoint: {error.reason}") from None
        try:
            self.header, self._entries = self._read_header()
        except BaseException:
            self._handle.close()
            raise

    def __enter__(self) -> CheckpointFile:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the file (the header stays readable)."""
        self._handle.close()

    @property
    def layout(self) -> TensorLayout:
        """Every tensor's declared shape and dtype name."""
        return {name: (shape, dtype) for name, (shape, dtype, _, _) in self._entries.items()}

    def _read_header(self) -> tuple[dict[str, Any], dict[str, tuple]]:
        path, handle = self.path, self._handle
        size = os.fstat(handle.fileno()).st_size
        head = bytearray(8)
        if not _read_exactly(handle, 0, memoryview(head)):
            raise _unreadable(path, f"a file of {size} bytes has no safetensors header")
        length = int.from_bytes(head, "little")
        if length > MAX_FILE_HEADER_BYTES:
            limit = f"(at most {MAX_FILE_HEADER_BYTES})"
            raise _unreadable(path, f"a header of {length} bytes {limit}", bytes(head))
        if 8 + length > size:
            raise _unreadable(path, f"its {length}-byte header runs past the end of the file")
        text = bytearray(length)
        if not _read_exactly(handle, 8, memoryview(text)):
            raise _unreadable(path, "the file ended inside its header")
        try:
            document = _parse_json(text.decode("utf-8"))
        except ValueError as error:  # UnicodeDecodeError included
            raise _unreadable(path, error, bytes(head)) from None
        if not isinstance(document, dict):
            raise _unreadable(path, "its header is not a JSON object")
        metadata = document.pop("__metadata__", None) or {}
        if not isinstance(metadata, dict) or not all(
            isinstance(value, str) and len(key) <= MAX_KEY_LENGTH for key, value in metadata.items()
        ):
            raise _unreadable(path, "its metadata is not a map of short names to strings")
        entries = _tensor_entries(path, document, size - 8 - length)
        self._data_start = 8 + length
        if METADATA_KEY not in metadata:
            raise CheckpointError(f"{path} is a safetensors file but not an sb3_decil checkpoint")
        text = metadata[METADATA_KEY]
        if len(text) > MAX_HEADER_BYTES:
            raise CheckpointError(
                f"{path} has {len(text)} bytes of metadata (at most {MAX_HEADER_BYTES})"
            )
        try:
            header = _parse_json(text)
        except ValueError as error:
            raise _unreadable(path, error) from None
        if not isinstance(header, dict):
            raise CheckpointError(f"{path} has sb3_decil metadata that is not a JSON object")
        problem = _document_problem(header)
        if problem is not None:
            raise CheckpointError(f"{path} has sb3_decil metadata that is refused: {problem}")
        version = header.get("format_version")
        if type(version) is not int or version not in READABLE_VERSIONS:
            raise CheckpointError(
                f"{path} has checkpoint format version {short_repr(version)}"
                f"{' (not an integer)' if type(version) is not int else ''}; this sb3_decil "
                f"({__version__}) reads version {FORMAT_VERSION} (and the older 1)"
            )
        _check_metadata_checksum(path, header, version)
        return header, entries

    def read_into(
        self, tensors: dict[str, torch.Tensor], may_be_infinite: Collection[str] = ()
    ) -> None:
        """Fill ``tensors`` (name -> tensor of the declared shape and dtype, on any device; a
        contiguous CPU tensor is read into in place) from the file, then check them against
        the header's tensor checksum (format 2 always has one, format-1 files written before
        0.2 have none) and refuse NaN, or inf outside ``may_be_infinite``. CheckpointError
        otherwise; the tensors' content is then undefined."""
        path = self.path
        if set(tensors) != set(self._entries):
            raise CheckpointError(f"{path} holds other tensors than expected")
        for name, (shape, dtype, start, end) in self._entries.items():
            tensor = tensors[name]
            if tuple(tensor.shape) != shape or SAFETENSORS_DTYPES.get(tensor.dtype) != dtype:
                raise CheckpointError(f"{path}: tensor {name!r} differs from what was expected")
            in_place = tensor.device.type == "cpu" and tensor.is_contiguous()
            target = tensor if in_place else torch.empty(shape, dtype=tensor.dtype)
            if end > start:
                buffer = target.view(-1).view(torch.uint8).numpy().data
                if not _read_exactly(self._handle, self._data_start + start, buffer):
                    raise _unreadable(path, "the file ended inside its tensors")
            if not in_place:
                with torch.no_grad():
                    tensor.copy_(target)
        expected = self.header.get("tensor_sha256")
        if expected is not None and expected != tensor_checksum(tensors):
            raise CheckpointError(f"{path} is corrupt: its tensors do not match their checksum")
        bad = non_finite_entry(tensors, may_be_infinite)
        if bad is not None:
            raise CheckpointError(f"{path} holds non-finite values (NaN or inf) in {bad!r}")

    def read_tensors(
        self, device: torch.device | str = "cpu", may_be_infinite: Collection[str] = ()
    ) -> dict[str, torch.Tensor]:
        """Every tensor, new, as :meth:`read_into` checks them, on ``device``."""
        tensors = {
            name: torch.empty(shape, dtype=DTYPES_BY_NAME[dtype])
            for name, (shape, dtype, _, _) in self._entries.items()
        }
        self.read_into(tensors, may_be_infinite)
        return {name: tensor.to(device) for name, tensor in tensors.items()}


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


def read_header(path: str | os.PathLike) -> tuple[dict[str, Any], TensorLayout]:
    """``(header, layout)`` of a checkpoint, loading no tensor: the JSON metadata (format version
    and checksum checked) and every tensor's declared shape and dtype.
    :class:`~sb3_decil.errors.CheckpointError` otherwise."""
    with CheckpointFile(path) as file:
        return file.header, file.layout


def read_checkpoint(
    path: str | os.PathLike,
    device: torch.device | str = "cpu",
    may_be_infinite: Collection[str] = (),
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """``(tensors, header)`` of a checkpoint, read from one open file and checked
    (:class:`CheckpointFile`)."""
    with CheckpointFile(path) as file:
        return file.read_tensors(device, may_be_infinite), file.header

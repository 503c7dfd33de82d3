"""Files written atomically: the new content goes to a temp file beside the target, is synced,
then renamed over the target, so a crash mid-write leaves the previous file intact.

Policy checkpoints (``policy.save``) and demos (``Demos.save``) are written through
:func:`atomic_write`; :func:`as_path` checks a path argument and :func:`starts_like_safetensors`
tells a checkpoint file from others without reading it whole.
"""

from __future__ import annotations

import glob
import os
import secrets
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from sb3_decil.errors import SaveError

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


def starts_like_safetensors(path: str | os.PathLike) -> bool:
    """Whether the file at ``path`` begins as a safetensors file (what policies' ``save``
    writes): an 8-byte little-endian header length, then the header's JSON object."""
    try:
        with open(path, "rb") as handle:
            head = handle.read(9)
    except OSError:
        return False
    return len(head) == 9 and head[8:] == b"{" and int.from_bytes(head[:8], "little") > 1

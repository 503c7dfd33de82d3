"""Files written atomically: the new content goes to a temp file beside the target, is synced,
then renamed over the target, so a crash mid-write leaves the previous file intact.

Policy checkpoints (``policy.save``) and demos (``Demos.save``) are written through
:func:`atomic_write`, and read through :func:`open_regular_file`, which refuses FIFOs, devices
and sockets before opening them; :func:`as_path` checks a path argument (expanding ``~``) and
:func:`starts_like_safetensors` tells a checkpoint file from others by its first bytes.
"""

from __future__ import annotations

import glob
import io
import os
import secrets
import stat
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from sb3_decil.errors import SaveError

STALE_TEMP_SECONDS = 3600
"""A leftover temp file of a killed save is removed by the next save of the same target when
its writer process is gone or it is older than this."""


TEMP_STEM_LENGTH = 200
"""A temp file is named after the first this many characters of its target's name (plus 30
more characters, within the usual 255-character limit on a file name)."""


def _temp_stem(path: Path) -> str:
    return path.name[:TEMP_STEM_LENGTH]


def _temp_files(path: Path) -> list[Path]:
    return list(path.parent.glob(f".{glob.escape(_temp_stem(path))}.*.tmp"))


def _remove_stale_temp_files(path: Path) -> None:
    """Delete temp files of earlier saves of ``path`` whose writer died (pid gone) or that are
    older than :data:`STALE_TEMP_SECONDS`; a concurrent live save keeps its file."""
    for temp in _temp_files(path):
        parts = temp.name[len(_temp_stem(path)) + 2 : -len(".tmp")].split(".")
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
    """``path`` (a str or os.PathLike) as a Path, a leading ``~`` expanded to the home folder
    (as the shell would); :class:`TypeError` naming ``what`` otherwise."""
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"{what} must be a str or os.PathLike, got {type(path).__name__}")
    try:
        return Path(path).expanduser()
    except RuntimeError:  # no home folder to expand to: the path as given
        return Path(path)


def file_kind(mode: int) -> str:
    """What a ``st_mode`` describes, for messages: "a folder", "a FIFO", "a device"..."""
    kinds = (
        (stat.S_ISDIR, "a folder"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    )
    return next((name for test, name in kinds if test(mode)), "not a regular file")


def _reason(error: OSError) -> str:
    return error.strerror or str(error) or type(error).__name__


class UnreadableFileError(OSError):
    """:func:`open_regular_file` cannot read a path; ``reason`` says why in a few words and
    ``missing`` is True when nothing is there (callers word their own named error)."""

    def __init__(self, path: Path, reason: str, missing: bool = False) -> None:
        super().__init__(f"cannot read {path}: {reason}")
        self.reason, self.missing = reason, missing


def open_regular_file(path: str | os.PathLike) -> io.FileIO:
    """``path`` opened for binary reading (unbuffered), after checking that it is a regular
    file (symlinks followed): a missing file, a folder, a FIFO, a device or a socket raises
    :class:`UnreadableFileError` before anything is opened (a FIFO would block, a device
    stream without end), as does any OS failure (a name too long, no permission). The open
    file is checked again (opened non-blocking, so a FIFO swapped in meanwhile cannot block);
    a regular file that replaced the checked one (a concurrent atomic save) is read."""
    path = as_path(path)
    try:
        before = os.stat(path)
    except FileNotFoundError:
        raise UnreadableFileError(path, "no such file", missing=True) from None
    except OSError as error:
        raise UnreadableFileError(path, _reason(error)) from None
    if not stat.S_ISREG(before.st_mode):
        raise UnreadableFileError(path, f"it is {file_kind(before.st_mode)}, not a regular file")
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        descriptor = os.open(path, flags | getattr(os, "O_BINARY", 0))
    except FileNotFoundError:  # removed since the check
        raise UnreadableFileError(path, "no such file", missing=True) from None
    except OSError as error:
        raise UnreadableFileError(path, _reason(error)) from None
    mode = os.fstat(descriptor).st_mode
    if not stat.S_ISREG(mode):
        os.close(descriptor)
        raise UnreadableFileError(path, f"it is {file_kind(mode)}, not a regular file")
    return os.fdopen(descriptor, "rb", buffering=0)


def check_save_target(path: str | os.PathLike) -> Path:
    """The file a save to ``path`` writes (a symlink's target);
    :class:`~sb3_decil.errors.SaveError` when it exists and is not a regular file (a folder, a
    FIFO, a device, a socket), so that a long run can refuse its output path before it starts."""
    path = as_path(path)
    try:
        path = Path(os.path.realpath(path)) if path.is_symlink() else path
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return path
    except OSError as error:
        raise SaveError(f"cannot save to {path}: {_reason(error)}") from error
    if not stat.S_ISREG(mode):
        raise SaveError(
            f"cannot save to {path}: it is {file_kind(mode)}, which a save never replaces"
        )
    return path


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any]) -> None:
    """Call ``write(handle)`` on a temp file in the target folder, fsync, then rename it.

    A missing parent folder is created. A symlink is written through (its target is replaced,
    the link stays). A target that exists but is not a regular file (a folder, a FIFO, a
    device such as ``/dev/null``, a socket) is never replaced:
    :class:`~sb3_decil.errors.SaveError`. Temp files left by killed earlier saves of the same
    target are removed. OS failures raise :class:`~sb3_decil.errors.SaveError` naming ``path``;
    the previous file is then intact.
    """
    path = check_save_target(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale_temp_files(path)
        # Not tempfile.mkstemp: it creates the file with mode 0600, which os.replace would keep.
        # Mode 0o666 lets the umask apply, as for a plain open(path, "wb").
        temp_name = path.parent / f".{_temp_stem(path)}.{os.getpid()}.{secrets.token_hex(8)}.tmp"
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


def starts_like_safetensors(head: bytes) -> bool:
    """Whether a file's first 9 bytes ``head`` begin a safetensors file (what policies'
    ``save`` writes): an 8-byte little-endian header length, then the header's JSON object."""
    return len(head) >= 9 and head[8:9] == b"{" and int.from_bytes(head[:8], "little") > 1


def read_head(path: Path, size: int = 16) -> bytes:
    """The first ``size`` bytes of the regular file at ``path``; ``b""`` when there is none (or
    it cannot be read): what a save checks before it replaces a file."""
    try:
        with open_regular_file(path) as handle:
            return handle.read(size)
    except OSError:
        return b""

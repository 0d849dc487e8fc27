"""Reading and writing files safely: atomic replacement, output paths checked
up front, and input files read only when they are regular UTF-8 files.

:func:`write_atomic` writes to a new, uniquely named temporary file in the
target's folder (created with ``O_CREAT | O_EXCL``, so it never opens a file or
symlink someone planted there), flushes and fsyncs it, then renames it onto the
target, so a reader sees the old file or the new one, never half of one. On any
failure the temporary file is removed and the old file is left as it was.

Only a regular file (or a symlink to one; the link itself is then replaced) is
ever replaced: a directory, a device such as ``/dev/full``, a FIFO or a dangling
symlink at the target is refused with a ParameterError before anything is written.
"""

from __future__ import annotations

import os
import secrets
import stat
from pathlib import Path

from .errors import ParameterError


def _describe(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _existing_mode(path: Path, what: str) -> int | None:
    """The permission bits of the regular file at `path`, None when nothing is
    there; ParameterError when something other than a regular file is."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    except OSError as e:
        raise ParameterError(f"{what} '{path}': cannot inspect it: {e.strerror}") from e
    if stat.S_ISLNK(st.st_mode):
        try:
            st = os.stat(path)
        except OSError:
            raise ParameterError(
                f"{what} '{path}' is a symlink to nothing; refusing to replace it"
            ) from None
    if not stat.S_ISREG(st.st_mode):
        raise ParameterError(
            f"{what} '{path}' exists and is {_describe(st.st_mode)}, not a regular file; "
            "refusing to replace it"
        )
    return stat.S_IMODE(st.st_mode)


def _create_temp(folder: Path, name: str) -> tuple[int, Path]:
    """A new file in `folder` with a random name: O_EXCL fails on anything that
    exists there, a planted symlink included. Mode 0o666 lets the umask decide."""
    flags = os.O_CREAT | os.O_EXCL | os.O_WRONLY | getattr(os, "O_CLOEXEC", 0)
    for _ in range(100):
        tmp = folder / f".{name}.{secrets.token_hex(8)}.tmp"
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name in '{folder}'")


def _check_folder(folder: Path, path: Path, what: str) -> None:
    if not folder.exists():
        raise ParameterError(f"{what} '{path}': the folder '{folder}' does not exist")
    if not folder.is_dir():
        raise ParameterError(f"{what} '{path}': '{folder}' is not a folder")


def check_writable_file(path: str | os.PathLike, what: str = "output file") -> Path:
    """Raise ParameterError unless :func:`write_atomic` could write `path`: its
    folder exists and takes new files, and nothing but a regular file is there.
    Meant to run before a long computation whose result goes to `path`."""
    path = Path(path)
    folder = path.parent
    _check_folder(folder, path, what)
    _existing_mode(path, what)
    try:
        fd, tmp = _create_temp(folder, path.name)
    except OSError as e:
        raise ParameterError(f"{what} '{path}': cannot write in '{folder}': {e.strerror}") from e
    os.close(fd)
    os.unlink(tmp)
    return path


def check_writable_folder(path: str | os.PathLike, what: str = "output folder") -> Path:
    """Raise ParameterError unless `path` is a folder new files can be written
    to, or could be created as one (its nearest existing parent is a writable
    folder). Nothing is created."""
    path = Path(path)
    existing = path
    while not existing.exists() and existing != existing.parent:
        if existing.is_symlink():
            raise ParameterError(f"{what} '{path}': '{existing}' is a symlink to nothing")
        existing = existing.parent
    if not existing.is_dir():
        if existing == path:
            raise ParameterError(f"{what} '{path}' exists and is not a folder")
        raise ParameterError(f"{what} '{path}': '{existing}' is not a folder")
    try:
        fd, tmp = _create_temp(existing, "probe")
    except OSError as e:
        raise ParameterError(f"{what} '{path}': cannot write in '{existing}': {e.strerror}") from e
    os.close(fd)
    os.unlink(tmp)
    return path


def write_atomic(path: str | os.PathLike, data: str | bytes, what: str = "file") -> None:
    """Replace `path` by `data` (str is written as UTF-8) atomically and durably.

    Raises ParameterError (the old file untouched) when the folder is missing,
    the target is not a regular file, or the write fails (disk full, no
    permission); the OSError is its ``__cause__``. An existing file keeps its
    permission bits; a new one gets the umask's.
    """
    path = Path(path)
    if isinstance(data, str):
        data = data.encode("utf-8")
    folder = path.parent
    _check_folder(folder, path, what)
    mode = _existing_mode(path, what)
    try:
        fd, tmp = _create_temp(folder, path.name)
    except OSError as e:
        raise ParameterError(f"cannot write {what} '{path}': {e.strerror}") from e
    try:
        try:
            if mode is not None:
                os.fchmod(fd, mode)
            view = memoryview(data)
            while view:  # os.write may write less than asked
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        finally:
            os.close(fd)
        # Checked again just before the rename: something may have appeared meanwhile.
        _existing_mode(path, what)
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise ParameterError(f"cannot write {what} '{path}': {e.strerror or e}") from e
        raise
    _fsync_folder(folder)


def _fsync_folder(folder: Path) -> None:
    """Make the rename itself durable where the platform allows it."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def read_text(path: str | os.PathLike, what: str, max_bytes: int) -> str:
    """The UTF-8 text of the regular file `path`. ParameterError naming `what`
    when it cannot be read, is not a regular file (a FIFO or device is never
    read, so this cannot block), is larger than `max_bytes` or is not UTF-8."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as e:
        raise ParameterError(f"cannot read {what} '{path}': {e.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ParameterError(f"{what} '{path}' is {_describe(st.st_mode)}, not a regular file")
        if st.st_size > max_bytes:
            raise ParameterError(f"{what} '{path}' is {st.st_size} bytes, more than {max_bytes}")
        chunks, size = [], 0
        while size <= max_bytes:  # the file may grow while it is read
            chunk = os.read(fd, 1 << 20)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as e:
        raise ParameterError(f"cannot read {what} '{path}': {e.strerror}") from None
    finally:
        os.close(fd)
    if size > max_bytes:
        raise ParameterError(f"{what} '{path}' is more than {max_bytes} bytes")
    try:
        return b"".join(chunks).decode("utf-8")
    except UnicodeDecodeError as e:
        raise ParameterError(
            f"{what} '{path}' is not UTF-8 text (byte {e.start} cannot be decoded)"
        ) from None

"""Safe file handling for every command: what may be opened, how outputs are written.

* **Inputs** are opened only when they are regular files (:func:`open_regular`): a FIFO, a socket, a
  device or a folder given where a file is expected is refused with a message naming it, instead of
  blocking forever or reading without end. The check is made on the opened descriptor (no race between
  the check and the open).
* **Outputs** are checked before anything is written (:func:`check_output`): a folder, a FIFO, a socket or
  a block device where a file is to be written is refused; so is a path under something that is not a
  folder. :func:`check_distinct` refuses a run whose outputs and inputs (or two outputs) are the same file
  — by device and inode when the file exists (symlinks and hard links included), by real path otherwise.
* **Whole-file outputs** (plots, images, JSON) are written to a temporary name in the same folder and
  renamed over the destination only when complete (:func:`atomic_path`): an existing file is never
  destroyed by a run that fails, and nobody ever sees half a file.
* **Image size cap** (:func:`check_pixels`): images and video frames larger than :data:`MAX_PIXELS`
  (64 Mpx by default) are refused from their header, before any pixel is decoded. Raise or lower it with
  the ``max_pixels=`` parameter of the readers or the environment variable ``TAGSIGHT_MAX_PIXELS``.
"""

from __future__ import annotations

import contextlib
import errno
import os
import pathlib
import secrets
import stat
from typing import Iterator, Sequence

__all__ = [
    "MAX_PIXELS",
    "ENV_MAX_PIXELS",
    "WriteError",
    "max_pixels",
    "check_pixels",
    "open_regular",
    "check_output",
    "check_distinct",
    "atomic_path",
    "file_kind",
    "describe_error",
]

MAX_PIXELS = 8192 * 8192
"""The default cap on an image's or video frame's pixel count (width x height), about 67 million."""

ENV_MAX_PIXELS = "TAGSIGHT_MAX_PIXELS"
"""Environment variable that overrides :data:`MAX_PIXELS` (a positive integer)."""


class WriteError(OSError):
    """An output could not be written (disk full, file too large, I/O error...); the message names the
    path. What was written before stays consistent (see the writers' documentation)."""


def describe_error(e: BaseException) -> str:
    """One line for an exception: an OSError made with a full message (``OSError(errno, "path: what")``)
    gives that message without the ``[Errno N]`` prefix; one from the OS gives "path: reason"."""
    if isinstance(e, OSError) and e.strerror:
        if e.filename is not None:
            return f"{os.fspath(e.filename)}: {e.strerror}"
        return str(e.strerror)
    s = str(e).strip()
    return s.splitlines()[0] if s else e.__class__.__name__


def max_pixels(override: int | None = None) -> int:
    """The pixel cap in force: ``override`` when given, else ``$TAGSIGHT_MAX_PIXELS``, else
    :data:`MAX_PIXELS`."""
    if override is not None:
        v, where = override, "max_pixels"
    else:
        env = os.environ.get(ENV_MAX_PIXELS)
        if env is None or env.strip() == "":
            return int(MAX_PIXELS)
        v, where = env.strip(), ENV_MAX_PIXELS
    try:
        n = int(v)
    except (TypeError, ValueError):
        raise ValueError(f"{where} must be a positive integer number of pixels, not {v!r}") from None
    if isinstance(v, bool) or n < 1:
        raise ValueError(f"{where} must be a positive integer number of pixels, not {v!r}")
    return n


def check_pixels(width: int, height: int, path, what: str = "image", cap: int | None = None) -> None:
    """Raises ValueError naming ``path``, the size and the cap when width x height exceeds the cap."""
    limit = max_pixels(cap)
    w, h = int(width), int(height)
    if w * h > limit:
        raise ValueError(
            f"{os.fspath(path)}: {what} is {w}x{h} ({w * h / 1e6:.1f} Mpx), over the size cap of {limit} pixels "
            f"({limit / 1e6:.1f} Mpx; set {ENV_MAX_PIXELS} or max_pixels= to change it)"
        )


def file_kind(mode: int) -> str:
    """A word for the kind of file ``st_mode`` describes."""
    if stat.S_ISREG(mode):
        return "regular file"
    if stat.S_ISDIR(mode):
        return "folder"
    if stat.S_ISFIFO(mode):
        return "FIFO (named pipe)"
    if stat.S_ISSOCK(mode):
        return "socket"
    if stat.S_ISCHR(mode):
        return "character device"
    if stat.S_ISBLK(mode):
        return "block device"
    return "special file"


def _describe(path: str, what: str) -> str:
    return f"{what} {path}" if what else path


def open_regular(path, what: str = "", mode: str = "rb", max_bytes: int | None = None):
    """Opens ``path`` for reading if, and only if, it is a regular file (symlinks followed).

    The file is opened non-blocking first (so a FIFO cannot block the open), checked with ``fstat``, then
    switched back to blocking. Raises FileNotFoundError / ValueError naming ``what`` and the path.
    ``max_bytes``: refuse files larger than this (for small configuration files).
    """
    p = os.fspath(path)
    label = _describe(p, what)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(p, flags)
    except FileNotFoundError:
        raise FileNotFoundError(errno.ENOENT, f"{label}: no such file") from None
    except IsADirectoryError:
        raise ValueError(f"{label}: is a folder, not a file") from None
    except OSError as e:
        raise ValueError(f"{label}: cannot open it ({e.strerror or e})") from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise ValueError(f"{label}: is a folder, not a file")
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"{label}: is a {file_kind(st.st_mode)}, not a regular file (only regular files are read)")
        if max_bytes is not None and st.st_size > max_bytes:
            raise ValueError(f"{label}: {st.st_size} bytes, larger than the {max_bytes} bytes such a file can be")
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        f = os.fdopen(fd, mode)
    except BaseException:
        os.close(fd)
        raise
    return f


def _nearest_existing(p: pathlib.Path) -> pathlib.Path:
    q = p
    while not os.path.lexists(q) and q != q.parent:
        q = q.parent
    return q


def check_output(path, what: str = "output", folder: bool = False) -> str:
    """Checks, before anything is written, that ``path`` can be an output file (``folder=True``: an output
    folder). Refuses, with a message naming ``what`` and the path: a folder where a file is wanted (or a
    file where a folder is), a FIFO, a socket or a block device (writing them blocks or destroys data), a
    path below something that is not a folder, and a location that is not writable. A missing path is
    fine (it and its folders are created when written). Character devices such as /dev/null are allowed.
    Returns the path as a string."""
    p = os.fspath(path)
    label = _describe(p, what)
    if p == "":
        raise ValueError(f"{what}: empty path")
    try:
        st = os.stat(p)
    except FileNotFoundError:
        st = None
    except NotADirectoryError:
        raise ValueError(f"{label}: a part of the path is not a folder") from None
    except OSError as e:
        raise ValueError(f"{label}: cannot use it ({e.strerror or e})") from None
    if st is not None:
        if folder:
            if not stat.S_ISDIR(st.st_mode):
                raise ValueError(f"{label}: exists and is a {file_kind(st.st_mode)}, not a folder")
        elif stat.S_ISDIR(st.st_mode):
            raise ValueError(f"{label}: is a folder (give a file name)")
        elif not (stat.S_ISREG(st.st_mode) or stat.S_ISCHR(st.st_mode)):
            raise ValueError(f"{label}: is a {file_kind(st.st_mode)}; outputs must be regular files")
        if not os.access(p, os.W_OK):
            raise ValueError(f"{label}: not writable (permission denied)")
        if not folder and stat.S_ISREG(st.st_mode):
            parent = os.path.dirname(os.path.realpath(p)) or "."
            if not os.access(parent, os.W_OK | os.X_OK):
                raise ValueError(f"{label}: its folder {parent} is not writable (permission denied)")
        return p
    # Missing: the nearest existing ancestor must be a writable folder (the rest is created).
    anc = _nearest_existing(pathlib.Path(os.path.abspath(p)).parent)
    try:
        ast = os.stat(anc)
    except OSError as e:
        raise ValueError(f"{label}: cannot create it ({anc}: {e.strerror or e})") from None
    if not stat.S_ISDIR(ast.st_mode):
        raise ValueError(f"{label}: cannot create it ({anc} is a {file_kind(ast.st_mode)}, not a folder)")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise ValueError(f"{label}: cannot create it (folder {anc} is not writable: permission denied)")
    return p


def _identity(p: str):
    """(device, inode) of an existing file, else its normalised real path."""
    try:
        st = os.stat(p)
        return ("inode", st.st_dev, st.st_ino)
    except OSError:
        return ("path", os.path.normcase(os.path.realpath(p)))


def check_distinct(inputs: Sequence[tuple[str, object]], outputs: Sequence[tuple[str, object]]) -> None:
    """Refuses (ValueError, one line) a run in which an output is the same file as an input or as another
    output. ``inputs`` / ``outputs``: (label, path) pairs; None paths are skipped. Same file means the same
    device and inode when the file exists (so symlinks and hard links count), else the same real path.
    Character devices (e.g. /dev/null given twice) are not compared."""
    seen: list[tuple[object, str, str, bool]] = []
    for role, items in (("input", inputs), ("output", outputs)):
        for label, path in items:
            if path is None:
                continue
            p = os.fspath(path)
            try:
                if stat.S_ISCHR(os.stat(p).st_mode):
                    continue
            except OSError:
                pass
            ident = _identity(p)
            for other_ident, other_label, other_path, other_is_output in seen:
                if ident == other_ident and (role == "output" or other_is_output):
                    whose = "the input" if not other_is_output else "another output"
                    raise ValueError(f"{_describe(p, label)} is the same file as {_describe(other_path, other_label)}: "
                                     f"refusing to overwrite {whose} (give a different file)")
            seen.append((ident, label, p, role == "output"))


@contextlib.contextmanager
def atomic_path(path, what: str = "output") -> Iterator[str]:
    """Yields a temporary path in the destination's folder (same extension, so writers that go by the
    extension still do); when the block ends without an exception the file is renamed over ``path``,
    otherwise it is removed and ``path`` is left as it was. Missing folders are created. When ``path`` is a
    character device (e.g. /dev/null) the path itself is yielded (a device is never renamed over).
    OSErrors are re-raised as :class:`WriteError` naming ``path``."""
    p = os.fspath(path)
    try:
        st = os.stat(p)
    except OSError:
        st = None
    if st is not None and stat.S_ISCHR(st.st_mode):
        yield p
        return
    # Through a symlink: write next to, and rename over, the file it points to.
    final = os.path.realpath(p) if os.path.islink(p) else p
    folder = os.path.dirname(final) or "."
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as e:
        raise WriteError(e.errno, f"{_describe(p, what)}: cannot create its folder ({e.strerror or e})") from None
    base = os.path.basename(final)
    stem, ext = os.path.splitext(base)
    tmp = os.path.join(folder, f".{stem}.tmp-{os.getpid()}-{secrets.token_hex(3)}{ext}")
    ok = False
    try:
        yield tmp
        try:
            if st is not None and stat.S_ISREG(st.st_mode):
                os.chmod(tmp, stat.S_IMODE(st.st_mode))
            os.replace(tmp, final)
        except OSError as e:
            raise WriteError(e.errno, f"{_describe(p, what)}: cannot write it ({e.strerror or e})") from None
        ok = True
    except OSError as e:
        if isinstance(e, WriteError):
            raise
        raise WriteError(e.errno, f"{_describe(p, what)}: cannot write it ({e.strerror or e})") from None
    finally:
        if not ok:
            with contextlib.suppress(OSError):
                os.unlink(tmp)

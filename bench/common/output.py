"""The one way compass-bench writes a file a user asked for.

Rules (issue 18), held for every kind of output (CSV, JSON, PNG, HTML):

* Only regular files are written. A device node, FIFO, socket or folder where a file is
  to go is refused with one line; nothing is opened on it.
* A symbolic link is followed: its target is replaced, atomically, in the target's own
  folder; the link stays a link.
* Atomic: the content goes to a temporary file in the same folder, is fsynced, and renamed
  over the old file. A killed process leaves the old file or the whole new one, never a
  truncated one, and nothing is created before the work that fills it has succeeded.
* Permissions: a new file gets 0666 minus the umask (as ``open()`` would); a replaced file
  keeps the permission bits it had.
* Paths are checked with :func:`check_output` (or :func:`check_output_dir`) *before* any
  measurement starts: :class:`OutputError` with exit 2 for a path that cannot be an output,
  3 for a permission or I/O problem.

A stream that grows while it is recorded uses :class:`PartialFile`: ``FILE.partial`` gets
whole lines at least once a second and is renamed to ``FILE`` at the end.
"""

from __future__ import annotations

import errno
import os
import stat
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from bench.common.progress import progress_event
from drivers.errors import ExitCode

EXIT_BAD_PATH = ExitCode.USAGE  # the path cannot be an output: a folder, a device, a missing parent folder
EXIT_IO = ExitCode.LINK  # permission denied, read-only file system, disk full

PARTIAL_SUFFIX = ".partial"
FLUSH_EVERY_S = 0.5  # a growing file gets its whole lines at least this often

_umask_lock = threading.Lock()


class OutputError(Exception):
    """An output path that cannot be written; ``exit_code`` is 2 (bad path) or 3 (permission, I/O)."""

    def __init__(self, message: str, exit_code: int = EXIT_BAD_PATH) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def _label(path: Path, flag: str) -> str:
    return f"{flag} {path}" if flag else str(path)


def file_kind(mode: int) -> str:
    """What a non-regular file is, in words ("a FIFO"); the input rule (bench.common.inputs) says it too."""
    return _kind(mode) or "a regular file"


def _kind(mode: int) -> str | None:
    """What a non-regular file is, or None for a regular file."""
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def resolve(path: str | os.PathLike[str]) -> Path:
    """The file a write to ``path`` really replaces: symbolic links followed (even a dangling one)."""
    return Path(os.path.realpath(os.fspath(path)))


def _io_error(label: str, exc: OSError) -> OutputError:
    reason = exc.strerror or str(exc)
    code = EXIT_BAD_PATH if exc.errno in (errno.ENOENT, errno.ENOTDIR, errno.EISDIR, errno.ENAMETOOLONG) else EXIT_IO
    return OutputError(f"{label}: cannot write: {reason}", code)


def _check_folder(folder: Path, label: str) -> None:
    try:
        st = os.stat(folder)
    except FileNotFoundError:
        raise OutputError(f"{label}: the folder {folder} does not exist") from None
    except OSError as exc:
        raise _io_error(label, exc) from None
    if not stat.S_ISDIR(st.st_mode):
        raise OutputError(f"{label}: {folder} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{label}: cannot write in the folder {folder}: permission denied", EXIT_IO)


def _stat_or_none(target: Path, label: str) -> os.stat_result | None:
    """The file's stat, None where nothing is there yet; any other failure is OutputError naming ``label``."""
    try:
        return os.stat(target)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise _io_error(label, exc) from None


def check_output(path: str | os.PathLike[str], flag: str = "") -> Path:
    """Check that ``path`` can take an output file; returns the real file to be replaced.

    Nothing is created. OutputError (exit 2 or 3) says what is wrong, naming ``flag``.
    """
    given = Path(os.fspath(path))
    label = _label(given, flag)
    if not os.fspath(path):
        raise OutputError(f"{flag or 'output'}: an empty file name")
    target = resolve(given)
    st = _stat_or_none(target, label)
    if st is not None:
        kind = _kind(st.st_mode)
        if kind is not None:
            what = f"{given} leads to {target}, which is {kind}" if os.path.islink(given) else f"{given} is {kind}"
            raise OutputError(f"{label}: {what}, not a regular file: give a file name")
        if not os.access(target, os.W_OK):
            raise OutputError(f"{label}: the file is read-only: permission denied", EXIT_IO)
    _check_folder(target.parent, label)
    return target


def _identity(path: Path) -> tuple[str, object]:
    """What names one file: its device and inode when it exists (through symbolic links, hard links
    alike), else the real path it would be created at."""
    try:
        st = os.stat(path)
    except OSError:
        return ("path", str(resolve(path)))
    return ("inode", (st.st_dev, st.st_ino))


Named = tuple[str, str | os.PathLike[str] | None]


def check_distinct(outputs: Sequence[Named], inputs: Sequence[Named] = ()) -> None:
    """The one output rule (issue 29): no output of a command is the same file as one of its inputs (a
    capture, a calibration, limits, the board's NVM image, the results database) or as another of its
    outputs, by device and inode through symbolic links. Checked before anything is read or written;
    OutputError (exit 2) names both options. ``(flag, path)`` pairs; a path of None or "" is skipped."""
    def name(flag: str, path: str | os.PathLike[str]) -> str:
        return f"{flag}{'' if flag.endswith('=') else ' '}{os.fspath(path)}"

    seen: dict[tuple[str, object], str] = {}
    for flag, path in inputs:
        if path:
            seen.setdefault(_identity(Path(os.fspath(path))), name(flag, path))
    inputs_seen = dict(seen)
    for flag, path in outputs:
        if not path:
            continue
        key = _identity(Path(os.fspath(path)))
        other = seen.get(key)
        if other is not None:
            what = "an input of this command" if key in inputs_seen and seen[key] == inputs_seen[key] else \
                "another output of this command"
            raise OutputError(f"{name(flag, path)}: the same file as {other} ({what}): nothing read or written; "
                              f"give {flag} a file of its own")
        seen[key] = name(flag, path)


def check_output_dir(path: str | os.PathLike[str], flag: str = "", names: tuple[str, ...] = ()) -> Path:
    """Check a folder that will receive output files (created at the end if missing).

    The folder must be a folder (or not exist yet, in an existing writable parent); each of
    ``names`` already in it must be a regular file.
    """
    given = Path(os.fspath(path))
    label = _label(given, flag)
    if not os.fspath(path):
        raise OutputError(f"{flag or 'output'}: an empty folder name")
    target = resolve(given)
    st = _stat_or_none(target, label)
    if st is None:
        _check_folder(target.parent, label)
        return target
    if not stat.S_ISDIR(st.st_mode):
        raise OutputError(f"{label}: {given} is {_kind(st.st_mode) or 'a file'}, not a folder")
    if not os.access(target, os.W_OK | os.X_OK):
        raise OutputError(f"{label}: cannot write in the folder {given}: permission denied", EXIT_IO)
    for name in names:
        check_output(target / name, flag)
    return target


def make_dir(path: str | os.PathLike[str], flag: str = "") -> Path:
    """Create an output folder once there is something to put in it (check_output_dir checked it before)."""
    target = resolve(path)
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _io_error(_label(Path(os.fspath(path)), flag), exc) from None
    if not target.is_dir():
        raise OutputError(f"{_label(Path(os.fspath(path)), flag)}: not a folder")
    return target


def _umask() -> int:
    with _umask_lock:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def _mode_for(target: Path) -> int:
    try:
        st = os.stat(target)
        if stat.S_ISREG(st.st_mode):
            return stat.S_IMODE(st.st_mode)
    except OSError:
        pass
    return 0o666 & ~_umask()


def _write_all(fd: int, view: memoryview) -> None:
    while view:
        written = os.write(fd, view)
        view = view[written:]


def write_atomic(path: str | os.PathLike[str], data: str | bytes, flag: str = "") -> Path:
    """Replace ``path`` (its symlink target) by ``data`` atomically; returns the real path written."""
    target = check_output(path, flag)
    payload = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    label = _label(Path(os.fspath(path)), flag)
    import tempfile  # here, not at the top: a command that writes no file does not pay its 5 ms of start-up

    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:
        raise _io_error(label, exc) from None
    try:
        try:
            os.fchmod(fd, _mode_for(target))
            half = len(payload) // 2
            _write_all(fd, memoryview(payload)[:half])
            progress_event("write-half", target.name)  # the kill harness may stop us mid-write, too
            _write_all(fd, memoryview(payload)[half:])
            os.fsync(fd)
        finally:
            os.close(fd)
        progress_event("write", target.name)  # the kill harness may stop us here: the old file must stand
        os.replace(tmp, target)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise _io_error(label, exc) from None
        raise
    _fsync_dir(target.parent)
    _remove_stale_temporaries(target)
    return target


STALE_TEMPORARY_S = 600.0  # a temporary file of ours this old was left by a killed writer


def _remove_stale_temporaries(target: Path) -> None:
    """Temporary files a killed writer of this same file left behind (``.NAME.*.tmp``, old enough
    that no live writer can own them) go once the file has been written whole."""
    now = time.time()
    try:
        import glob  # here: only a leftover's clean-up needs it

        candidates = list(target.parent.glob(f".{glob.escape(target.name)}.*.tmp"))
    except OSError:
        return
    for path in candidates:
        try:
            st = os.lstat(path)
            if stat.S_ISREG(st.st_mode) and now - st.st_mtime > STALE_TEMPORARY_S:
                os.unlink(path)
        except OSError:
            pass


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def figure_png(fig: Any, **savefig_kw: Any) -> bytes:
    """A matplotlib figure as PNG bytes, so that it can be written atomically."""
    import io
    buf = io.BytesIO()
    fig.savefig(buf, format="png", **savefig_kw)
    return buf.getvalue()


class PartialFile:
    """A text file that grows as ``FILE.partial`` and becomes ``FILE`` when :meth:`finish` is called.

    Only whole lines reach the disk (a kill leaves whole lines), at least every
    ``flush_every_s`` seconds of real time; ``FILE`` itself is untouched until ``finish``,
    which fsyncs and renames. ``abandon`` leaves the ``.partial`` where it is.
    """

    def __init__(self, path: str | os.PathLike[str], flag: str = "", flush_every_s: float = FLUSH_EVERY_S,
                 now: Callable[[], float] = time.monotonic) -> None:
        self.target = check_output(path, flag)
        self.given = Path(os.fspath(path))
        self.flag = flag
        self.partial = self.target.with_name(self.target.name + PARTIAL_SUFFIX)
        check_output(self.partial, flag)
        self.flush_every_s = flush_every_s
        self._now = now
        self._pending = bytearray()
        self._fd: int | None = None
        self._last_flush = now()
        self.finished = False

    @property
    def opened(self) -> bool:
        return self._fd is not None

    @property
    def label(self) -> str:
        return _label(self.given, self.flag)

    def open(self) -> None:
        """Create (or empty) ``FILE.partial``; call when the work that fills it has started."""
        try:
            fd = os.open(self.partial, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW | os.O_CLOEXEC,
                         0o666)
        except OSError as exc:
            raise _io_error(self.label, exc) from None
        try:
            os.fchmod(fd, _mode_for(self.target))
        except OSError:
            pass
        self._fd = fd
        self._last_flush = self._now()

    def write(self, text: str) -> int:
        if self._fd is None:
            self.open()
        self._pending += text.encode("utf-8")
        if self._now() - self._last_flush >= self.flush_every_s:
            self.flush()
        return len(text)

    def tick(self) -> None:
        """Flush if one is due: call it now and then when no data arrives, so a line never waits long."""
        if self._fd is not None and self._now() - self._last_flush >= self.flush_every_s:
            self.flush()

    def flush(self) -> None:
        """Write out every whole line held (a trailing part line waits for its end)."""
        self._last_flush = self._now()
        if self._fd is None:
            return
        cut = self._pending.rfind(b"\n") + 1
        if cut <= 0:
            return
        view = memoryview(self._pending)[:cut]
        try:
            while view:
                written = os.write(self._fd, view)
                view = view[written:]
        except OSError as exc:
            raise _io_error(self.label, exc) from None
        finally:
            view.release()
        del self._pending[:cut]

    def finish(self) -> Path:
        """Everything held goes out; ``FILE.partial`` is fsynced and renamed to ``FILE``."""
        if self._fd is None:
            self.open()
        if self._pending and not self._pending.endswith(b"\n"):
            self._pending += b"\n"
        self.flush()
        assert self._fd is not None
        try:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = None
            os.replace(self.partial, self.target)
        except OSError as exc:
            raise _io_error(self.label, exc) from None
        _fsync_dir(self.target.parent)
        self.finished = True
        return self.target

    def abandon(self) -> Path | None:
        """Keep what was written as ``FILE.partial`` (whole lines); returns it, or None if never opened."""
        if self._fd is None:
            return None
        try:
            self.flush()
        except OutputError:
            pass
        try:
            os.close(self._fd)
        except OSError:
            pass
        self._fd = None
        return self.partial

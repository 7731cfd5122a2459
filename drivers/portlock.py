"""A serial device held by one process at a time, as serial tools do it (minicom, picocom, uucp, ModemManager).

Two locks, both advisory, both released when the port closes or the process ends:

- a UUCP-style lock file, ``LCK..<device>`` (``/dev/ttyUSB0`` -> ``LCK..ttyUSB0``, ``/dev/pts/3`` ->
  ``LCK..pts_3``) holding the holder's PID in ASCII, ten characters and a newline (the HDB format),
  in ``/var/lock`` or, where that is not writable, a fallback directory (``$COMPASS_LOCK_DIR``, else
  ``compass-bench-locks`` in the temporary directory); a lock whose PID is gone is stale and is taken over;
- an exclusive ``flock`` on the device itself (pyserial's ``exclusive=True``), which also keeps out a
  program that does not read lock files but flocks the device.

The lock file is made whole under a temporary name and linked into place, so a second process never
reads half a PID. Within one process a device may be opened again (the lock is counted).
"""

from __future__ import annotations

import atexit
import errno
import os
import threading
from dataclasses import dataclass
from pathlib import Path

from firmware_protocol import precompiled

from .errors import LinkError

SYSTEM_LOCK_DIR = Path("/var/lock")
LOCK_DIR_ENV = "COMPASS_LOCK_DIR"


class PortInUseError(LinkError):
    """The device is held by another process (its lock file names the PID)."""

    def __init__(self, message: str, *, port: str = "", holder_pid: int | None = None) -> None:
        self.holder_pid = holder_pid
        super().__init__(message, port=port)


def lock_name(device: str) -> str:
    """The lock file's name for ``device``: ``LCK..`` and the path below /dev, '/' turned into '_'."""
    path = os.path.realpath(device)
    rel = path[len("/dev/"):] if path.startswith("/dev/") else path.lstrip("/")
    return "LCK.." + rel.replace("/", "_")


def fallback_lock_dir() -> Path:
    """Where lock files go when /var/lock is not writable: $COMPASS_LOCK_DIR, else a per-machine temp folder."""
    configured = os.environ.get(LOCK_DIR_ENV)
    if configured:
        return Path(configured)
    import tempfile  # here, not at import: opening a port string that is no device (mock://) needs none
    return Path(tempfile.gettempdir()) / "compass-bench-locks"


def lock_dirs() -> list[Path]:
    """Every directory a lock on a device may be in: /var/lock first (other serial tools'), then the fallback."""
    return [SYSTEM_LOCK_DIR, fallback_lock_dir()]


def _writable_dir() -> Path:
    if os.access(SYSTEM_LOCK_DIR, os.W_OK | os.X_OK):
        return SYSTEM_LOCK_DIR
    fallback = fallback_lock_dir()
    fallback.mkdir(mode=0o1777, parents=True, exist_ok=True)
    return fallback


def read_pid(path: Path) -> int | None:
    """The PID in a lock file: ASCII (HDB UUCP, what serial tools write) or the 4-byte binary of old UUCP."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError:
        return None
    text = data.strip()
    if text.isdigit():
        return int(text)
    if len(data) == 4:
        return int.from_bytes(data, "little")
    return None


def pid_alive(pid: int) -> bool:
    """True while a process with this PID exists (one of another user's counts: kill says EPERM)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def process_name(pid: int) -> str:
    """The holder's program name where /proc tells it, else ""."""
    try:
        return Path(f"/proc/{pid}/comm").read_text(encoding="utf-8", errors="replace").strip()
    except OSError:
        return ""


def flock_holder(device: str) -> int | None:
    """The PID holding a flock on ``device`` according to /proc/locks (Linux), or None."""
    try:
        st = os.stat(device)
        text = Path("/proc/locks").read_text(encoding="ascii", errors="replace")
    except OSError:
        return None
    want = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    for line in text.splitlines():
        fields = line.split()
        if len(fields) >= 6 and fields[1] == "FLOCK" and fields[5] == want and fields[4].isdigit():
            return int(fields[4])
    return None


_DATACLASS_CODE = precompiled.cached()  # the dataclasses below: precompiled methods (firmware_protocol/precompiled.py)


@dataclass
class _Held:
    path: Path
    count: int


_DATACLASS_CODE.close()  # the last dataclass of this module is made


_held: dict[str, _Held] = {}  # device (real path) -> the lock this process holds
_held_lock = threading.Lock()


def holder_description(pid: int) -> str:
    """Who a PID is, for the refusal: "another compass-bench process", the program's name, or "another process"."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        argv = []
    words = [Path(a.decode("utf-8", "replace")).name for a in argv if a]
    if "compass-bench" in words or any(a == "-m" and b == "bench" for a, b in zip(words, words[1:])):
        return "another compass-bench process"
    return process_name(pid) or "another process"


def _refusal(device: str, pid: int, path: Path) -> PortInUseError:
    return PortInUseError(f"in use by {holder_description(pid)} (PID {pid}, lock file {path}); wait for it to "
                          f"finish or stop it", port=device, holder_pid=pid)


def _check_foreign(device: str, name: str) -> None:
    """Refuse when a live process other than this one holds a lock on the device in any lock directory."""
    for folder in lock_dirs():
        path = folder / name
        pid = read_pid(path)
        if pid is not None and pid != os.getpid() and pid_alive(pid):
            raise _refusal(device, pid, path)


def _take(device: str, folder: Path, name: str) -> Path:
    """Link a whole lock file with our PID into place; a stale one (PID gone) is removed and the link tried again."""
    path = folder / name
    import tempfile
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", dir=folder)
    try:
        os.write(fd, f"{os.getpid():10d}\n".encode("ascii"))
        os.fchmod(fd, 0o644)
        os.close(fd)
        for _ in range(3):
            try:
                os.link(tmp, path)
                return path
            except FileExistsError:
                pid = read_pid(path)
                if pid is not None and pid != os.getpid() and pid_alive(pid):
                    raise _refusal(device, pid, path) from None
                try:  # stale (its process is gone) or unreadable: taken over
                    os.unlink(path)
                except FileNotFoundError:
                    pass
        raise LinkError(f"cannot take the lock file {path}: another process keeps replacing it", port=device)
    finally:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass


def acquire(device: str) -> str:
    """Lock ``device`` for this process; returns the key to :func:`release` it.

    Raises:
        PortInUseError: a live process holds a lock file on it (named by its PID).
        LinkError: no lock directory can be written.
    """
    key = os.path.realpath(device)
    name = lock_name(device)
    with _held_lock:
        held = _held.get(key)
        if held is not None:
            held.count += 1
            return key
        _check_foreign(device, name)
        try:
            path = _take(device, _writable_dir(), name)
        except OSError as exc:
            if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
                raise LinkError(f"cannot write a lock file for the port ({exc.strerror}: {exc.filename}); set "
                                f"{LOCK_DIR_ENV} to a writable directory", port=device) from None
            raise
        _held[key] = _Held(path, 1)
        return key


def release(key: str) -> None:
    """Give up one hold on the device; the lock file goes with the last (only if it still holds our PID)."""
    with _held_lock:
        held = _held.get(key)
        if held is None:
            return
        held.count -= 1
        if held.count > 0:
            return
        del _held[key]
        _remove_own(held.path)


def holds(device: str) -> bool:
    """True when this process holds the lock on ``device``."""
    return os.path.realpath(device) in _held


def _remove_own(path: Path) -> None:
    if read_pid(path) == os.getpid():
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass


@atexit.register
def _release_all() -> None:
    """At exit (a normal end, Ctrl-C's SystemExit, an uncaught exception), every lock file this process holds."""
    with _held_lock:
        for held in _held.values():
            _remove_own(held.path)
        _held.clear()

"""What the command line does so that no run loses data or runs away.

- :class:`SignalGuard`: SIGINT, SIGTERM and SIGHUP raise :class:`imgmesh.errors.Interrupted` in
  the main thread (the handler also records the signal, so an interruption that a compiled
  kernel's dispatcher wrapped into another exception, numba's ``SystemError: ... returned a
  result with an exception set``, is still known for what it is); SIGALRM does the same for the
  hard time limit (:meth:`SignalGuard.arm`).
- :func:`check_output`, :func:`check_output_directory`: an output that is the input (same path,
  symlink or hard link), a write-protected or non-regular existing file, or a directory where no
  file can be created are refused before any work.
- :class:`Outputs`: which outputs a run replaced, from their inode before and after (the atomic
  writer renames a new file into place, so the inode changes exactly when a file was written).

Exit codes of the command line (:data:`EXIT_CODES`) are defined here too.
"""
from __future__ import annotations

import contextlib
import os
import signal
import stat
import threading
from pathlib import Path

from oracles.files import probe_directory

from .errors import Interrupted, UsageError

__all__ = [
    "EXIT_CODES",
    "EXIT_INCOMPLETE",
    "EXIT_INTERNAL",
    "EXIT_OK",
    "EXIT_USAGE",
    "Outputs",
    "SignalGuard",
    "check_output",
    "check_output_directory",
    "exit_code_for_signal",
    "signal_name",
]

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_INCOMPLETE = 3
#: Every exit code of ``imgmesh`` and what it means (README, "Command line").
EXIT_CODES = {
    EXIT_OK: "success",
    EXIT_INTERNAL: "internal failure (one line; --debug shows the traceback)",
    EXIT_USAGE: "user error (bad path, format, option value, labels, criteria the image cannot resolve "
                "or that would exceed --max-vertices), before any work",
    EXIT_INCOMPLETE: "stopped by a limit (--time-limit or --max-vertices): the criteria are not met; "
                     "the mesh is written only with --allow-partial",
    128 + 1: "hang-up (SIGHUP)",
    128 + 2: "interrupted (SIGINT, Ctrl-C)",
    128 + 15: "terminated (SIGTERM)",
}

_NAMES = {getattr(signal, n): n for n in ("SIGINT", "SIGTERM", "SIGHUP", "SIGALRM") if hasattr(signal, n)}


def signal_name(signum: int) -> str:
    """``"SIGINT"``, ``"SIGTERM"``, ... for a signal number."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def exit_code_for_signal(signum: int) -> int:
    """128 + the signal number; the hard time limit (SIGALRM) is :data:`EXIT_INCOMPLETE`."""
    if signum == getattr(signal, "SIGALRM", None):
        return EXIT_INCOMPLETE
    return 128 + int(signum)


#: Seconds after which a signal that arrived inside a finaliser is raised again.
FINALIZER_RETRY = 0.005


def _in_finalizer(frame) -> bool:
    """Whether ``frame`` or a frame below it (its callers) is a ``__del__`` method."""
    while frame is not None:
        if frame.f_code.co_name == "__del__":
            return True
        frame = frame.f_back
    return False


class SignalGuard:
    """Handlers that turn SIGINT, SIGTERM, SIGHUP (and SIGALRM, the hard time limit) into
    :class:`Interrupted`, restored on exit. Only in the main thread; elsewhere it does nothing.

    Attributes
    ----------
    received : int or None
        The first signal received while the guard was active.
    """

    def __init__(self):
        self.received: int | None = None
        self._old: dict[int, object] = {}
        self._armed = False

    def _handler(self, signum, frame):
        if self.received is None:
            self.received = signum
        if _in_finalizer(frame) and hasattr(signal, "setitimer") and signal.SIGALRM in self._old:
            # Python prints and ignores an exception raised in a finaliser (numba and llvmlite
            # free compiler objects in theirs): the run would go on and stderr would carry a
            # traceback. Ask again just after, outside it (``received`` keeps this signal)
            signal.setitimer(signal.ITIMER_REAL, FINALIZER_RETRY)
            self._armed = True
            return
        raise Interrupted(signum, signal_name(signum))

    def __enter__(self) -> "SignalGuard":
        if threading.current_thread() is threading.main_thread():
            for signum in _NAMES:
                with contextlib.suppress(OSError, ValueError):
                    self._old[signum] = signal.signal(signum, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        self.disarm()
        for signum, old in self._old.items():
            with contextlib.suppress(OSError, ValueError, TypeError):
                signal.signal(signum, old)
        self._old.clear()

    def arm(self, seconds: float) -> None:
        """Raise :class:`Interrupted` (SIGALRM) in ``seconds``: the hard time limit."""
        if hasattr(signal, "setitimer") and signal.SIGALRM in self._old:
            signal.setitimer(signal.ITIMER_REAL, max(float(seconds), 1e-3))
            self._armed = True

    def disarm(self) -> None:
        if self._armed:
            signal.setitimer(signal.ITIMER_REAL, 0)
            self._armed = False

    def interruption(self, exc: BaseException) -> int | None:
        """The signal that ended the run with ``exc``, or None when none did.

        A signal received while the guard was on counts whatever exception it became (a
        compiled kernel's dispatcher turns the handler's exception into ``SystemError``); so
        does an :class:`Interrupted` or ``KeyboardInterrupt`` anywhere in ``exc``'s chain.
        """
        if self.received is not None:
            return self.received
        seen = set()
        while exc is not None and id(exc) not in seen:
            seen.add(id(exc))
            if isinstance(exc, Interrupted):
                return exc.signum
            if isinstance(exc, KeyboardInterrupt):
                return signal.SIGINT
            exc = exc.__cause__ or exc.__context__
        return None


def _same_file(a: Path, b: Path) -> bool:
    with contextlib.suppress(OSError):
        if os.path.realpath(a) == os.path.realpath(b):
            return True
        if a.exists() and b.exists():
            return os.path.samefile(a, b)  # hard links, bind mounts: same device and inode
    return False


def check_output(text: str, *, inputs=(), what: str = "OUTPUT") -> Path:
    """The output file ``text``, checked before any work.

    Raises
    ------
    UsageError
        ``text`` is a directory; its directory does not exist or no file can be created in
        it; it is one of ``inputs`` (the same path, a symlink to it or a hard link); it exists
        and is write-protected or not a regular file (a device, a FIFO).
    """
    path = Path(text)
    if path.is_dir():
        raise UsageError(f"{what} {text!r} is a directory")
    parent = path.parent
    if not parent.is_dir():
        raise UsageError(f"{what} {text!r}: directory {os.fspath(parent)!r} does not exist")
    for source in inputs:
        if _same_file(path, Path(source)):
            raise UsageError(f"{what} {text!r} is the input {os.fspath(source)!r}; writing it would destroy "
                             "the input: choose another name")
    if path.exists():
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            raise UsageError(f"{what} {text!r} exists and is not a regular file")
        if not st.st_mode & 0o222 or not os.access(path, os.W_OK):
            raise UsageError(f"{what} {text!r} is write-protected; it is not replaced (remove it or "
                             "choose another name)")
    try:
        probe_directory(parent)
    except OSError as exc:
        raise UsageError(f"{what} {text!r}: cannot create files in directory {os.fspath(parent)!r} "
                         f"({exc.strerror or exc})") from None
    return path


def check_output_directory(text: str, *, what: str) -> Path:
    """An output directory (created later if missing), checked before any work.

    Raises
    ------
    UsageError
        It exists and is not a directory; its parent does not exist; no file can be created in
        it (or, when it does not exist yet, in its parent).
    """
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{what} {text!r} exists and is not a directory")
    if not path.parent.is_dir():
        raise UsageError(f"{what} {text!r}: directory {os.fspath(path.parent)!r} does not exist")
    where = path if path.is_dir() else path.parent
    try:
        probe_directory(where)
    except OSError as exc:
        verb = "create files in" if where == path else "create the directory in"
        raise UsageError(f"{what} {text!r}: cannot {verb} {os.fspath(where)!r} ({exc.strerror or exc})") from None
    return path


class Outputs:
    """The state of a run's output files, to tell afterwards which were replaced.

    Parameters
    ----------
    paths : iterable of path-like
        The files the run may write.
    """

    def __init__(self, paths):
        self._before = {Path(p): self._identity(Path(p)) for p in paths}

    @staticmethod
    def _identity(path: Path):
        try:
            st = os.stat(path)
        except OSError:
            return None
        return (st.st_dev, st.st_ino)

    def replaced(self) -> list[Path]:
        """The files that are now another file than when this was made (written by the run)."""
        return [p for p, before in self._before.items()
                if (now := self._identity(p)) is not None and now != before]

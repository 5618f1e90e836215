"""Atomic file writes, for every writer of both packages.

A file is written into a temporary file in its target's directory and renamed over the target
only once it was written completely. On any failure or interruption (``KeyboardInterrupt``
included) the temporary file is removed and an existing target is left untouched. Several files
can be staged together (:func:`staged_files`) and are then renamed into place only after all of
them were written: all of them or none.

The temporary file is created empty with the usual permissions (``0o666`` under the umask), is
hidden (its name starts with ``.imgmesh-tmp-``) and ends with the target's name, so that writers
that choose a format by extension (``.nii.gz``, ``.vtu``) see the right one.

This module lives in :mod:`oracles` because that package must not import :mod:`imgmesh`;
:mod:`imgmesh.io` and :mod:`imgmesh.report` use it too.
"""
from __future__ import annotations

import contextlib
import os
import secrets
import signal
import threading
import time
from pathlib import Path

__all__ = ["TEMP_PREFIX", "Staging", "atomic_path", "checkpoint", "probe_directory", "staged_files"]

#: Start of every temporary file's name.
TEMP_PREFIX = ".imgmesh-tmp-"
#: Signals held back while a set of files is renamed into place, so that an interruption
#: comes before the first rename or after the last one, never between.
DEFERRED_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGALRM", "SIGHUP")
                         if hasattr(signal, name))
#: Test hook: a run whose environment has ``IMGMESH_TEST_PAUSE=<stage>`` creates the file named by
#: ``IMGMESH_TEST_PAUSE_FILE`` when it reaches that stage of :func:`checkpoint` and waits there (at
#: most ``PAUSE_SECONDS``) so that a test can signal it at a known point.
PAUSE_SECONDS = 120.0


def checkpoint(stage: str) -> None:
    """A named point of a run where tests may pause it (see ``IMGMESH_TEST_PAUSE``).

    Without the environment variable (every normal run) this only reads ``os.environ``.
    """
    if os.environ.get("IMGMESH_TEST_PAUSE") != stage:
        return
    marker = os.environ.get("IMGMESH_TEST_PAUSE_FILE")
    if marker:
        Path(marker).write_text(stage)
    end = time.monotonic() + PAUSE_SECONDS
    while time.monotonic() < end:  # a signal's handler raises out of this sleep
        time.sleep(0.05)


@contextlib.contextmanager
def _signals_deferred():
    """Block :data:`DEFERRED_SIGNALS` (main thread, POSIX) for the body; they are delivered after it."""
    if not hasattr(signal, "pthread_sigmask") or threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, DEFERRED_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def probe_directory(directory) -> None:
    """Check that files can be created in ``directory`` by creating (and removing) one.

    Permission bits alone do not tell (root, read-only mounts, ``/proc``), so this tries.

    Raises
    ------
    OSError
        With the reason, when no file can be created there.
    """
    probe = Path(directory) / f"{TEMP_PREFIX}{secrets.token_hex(4)}-probe"
    os.close(os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
    os.unlink(probe)


class Staging:
    """Temporary files beside their targets, renamed over them together by :meth:`commit`.

    Use it through :func:`staged_files`, which commits on success and aborts on failure.
    """

    def __init__(self) -> None:
        self._staged: list[tuple[Path, Path]] = []
        #: Targets renamed into place so far (all of them once :meth:`commit` returned).
        self.committed: list[Path] = []

    def temp_for(self, target) -> Path:
        """Reserve (create, empty) a temporary file in ``target``'s directory for ``target``.

        Parameters
        ----------
        target : str or path-like
            The file that :meth:`commit` will replace.

        Returns
        -------
        pathlib.Path
            The temporary file, named ``.imgmesh-tmp-<random>-<target's name>``.
        """
        target = Path(target)
        while True:
            tmp = target.with_name(f"{TEMP_PREFIX}{secrets.token_hex(4)}-{target.name}")
            try:
                os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
            except FileExistsError:
                continue
            break
        self._staged.append((tmp, target))
        return tmp

    def commit(self) -> None:
        """Rename every temporary file over its target, in the order reserved.

        SIGINT, SIGTERM, SIGALRM and SIGHUP are held back meanwhile (in the main thread), so an
        interruption lands before the first rename or after the last: all files or none.
        """
        checkpoint("commit")
        with _signals_deferred():
            for tmp, target in self._staged:
                os.replace(tmp, target)
                self.committed.append(target)
            self._staged.clear()
        checkpoint("committed")

    def abort(self) -> None:
        """Remove every temporary file not yet renamed (signals held back meanwhile)."""
        with _signals_deferred():
            for tmp, _ in self._staged:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(tmp)
            self._staged.clear()


@contextlib.contextmanager
def staged_files():
    """Context manager for writing several files at once, all or nothing.

    Yields a :class:`Staging`, whose ``temp_for(target)`` reserves a temporary path next to
    ``target``. On a normal exit every temporary file is renamed over its target; on any
    exception (``KeyboardInterrupt`` included) they are all removed, the targets are untouched
    and the exception propagates.

    Examples
    --------
    >>> with staged_files() as staging:                  # doctest: +SKIP
    ...     staging.temp_for("a.stl").write_bytes(a)
    ...     staging.temp_for("b.stl").write_bytes(b)
    """
    staging = Staging()
    try:
        yield staging
        staging.commit()
    except BaseException:
        staging.abort()
        raise


@contextlib.contextmanager
def atomic_path(target):
    """Context manager yielding a temporary path to write ``target`` into, atomically.

    Parameters
    ----------
    target : str or path-like

    Examples
    --------
    >>> with atomic_path("out.json") as tmp:             # doctest: +SKIP
    ...     tmp.write_text("{}")
    """
    with staged_files() as staging:
        yield staging.temp_for(target)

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
from pathlib import Path

__all__ = ["TEMP_PREFIX", "Staging", "atomic_path", "staged_files"]

#: Start of every temporary file's name.
TEMP_PREFIX = ".imgmesh-tmp-"


class Staging:
    """Temporary files beside their targets, renamed over them together by :meth:`commit`.

    Use it through :func:`staged_files`, which commits on success and aborts on failure.
    """

    def __init__(self) -> None:
        self._staged: list[tuple[Path, Path]] = []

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
        """Rename every temporary file over its target, in the order reserved."""
        for tmp, target in self._staged:
            os.replace(tmp, target)
        self._staged.clear()

    def abort(self) -> None:
        """Remove every temporary file not yet renamed."""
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

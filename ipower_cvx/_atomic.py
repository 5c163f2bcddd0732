"""Atomic file output: write to a temporary file beside the target, then rename over it."""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from collections.abc import Iterator

from .errors import IPowerError, OutputError


def output_target(path: str | os.PathLike) -> Path:
    """The file an output replaces: ``path``, or the regular file a symlink at ``path`` points
    to (written through). Anything else that is there (a device, a FIFO, a socket, a symlink to
    one) is refused, and so is a missing folder."""
    target = Path(path)
    if str(path) == "":
        raise OutputError("an output path is empty: name a file")
    if target.is_symlink() or target.exists():
        resolved = target.resolve()
        # a link to /dev/stdout resolves to /proc/PID/fd/pipe:[N], which does not exist
        if resolved.parts[:2] in (("/", "dev"), ("/", "proc")) and not resolved.is_file():
            raise OutputError(f"{path}: a link to {resolved}, a device or a process's stream; "
                              "only a regular file is replaced")
        if resolved.exists() and not resolved.is_file():
            kind = "a folder" if resolved.is_dir() else "not a regular file (a device, FIFO or socket)"
            raise OutputError(f"{path}: {kind}; only a regular file is replaced")
        target = resolved
    if not target.parent.is_dir():
        raise OutputError(f"{path}: folder {target.parent} does not exist")
    return target


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path; on success it replaces ``path`` (see :func:`output_target`), on
    any error it is removed.

    An interrupted or failed write therefore never leaves a half-written ``path`` behind, and a
    failure to write (no space, a file-size limit) is one :class:`OutputError` naming ``path``.
    """
    from .storage import is_uri, local_path

    path = local_path(path)
    if is_uri(path):
        with _store_path(str(path)) as local:
            yield local
        return
    target = output_target(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    except OSError as exc:
        raise OutputError(f"{path}: cannot write in folder {target.parent}: "
                          f"{exc.strerror or exc}") from None
    os.close(fd)
    try:
        yield Path(tmp)
        # mkstemp creates the file private (0600): give it the mode a plain open() would
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, target)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError) and not isinstance(exc, IPowerError):  # the machine's
            raise OutputError(f"{path}: cannot be written: {exc.strerror or exc}") from None
        raise


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


@contextmanager
def _store_path(uri: str) -> Iterator[Path]:
    """:func:`atomic_path` for a URI: a local temporary file, then uploaded to a temporary key
    beside the target and moved onto it, so that a reader of the store never sees half a file;
    on any error both temporaries are removed."""
    import uuid

    from .storage import open_store, store_call

    store = open_store(uri)
    key = store.path
    fd, tmp = tempfile.mkstemp(prefix=".ipower-cvx-upload-", suffix=".tmp")
    os.close(fd)
    staged = f"{key}.{uuid.uuid4().hex}.tmp"
    try:
        yield Path(tmp)

        def upload() -> None:
            with open(tmp, "rb") as local, store.filesystem.open_output_stream(staged) as remote:
                while block := local.read(1 << 22):
                    remote.write(block)
            store.filesystem.move(staged, key)

        store_call(uri, upload)
    except BaseException as exc:
        try:
            store.filesystem.delete_file(staged)
        except OSError:
            pass  # never uploaded
        if isinstance(exc, OSError) and not isinstance(exc, IPowerError):
            raise OutputError(f"{uri}: cannot be written: {exc.strerror or exc}") from None
        raise
    finally:
        Path(tmp).unlink(missing_ok=True)

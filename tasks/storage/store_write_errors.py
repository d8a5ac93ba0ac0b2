"""A store that cannot be written (disk full, read-only, no permission) as one line.

The operating system's error reaches the CLI as `internal error: OSError [Errno 28] ...`
otherwise, with neither the stage nor what to do. Only errors about paths inside the store (or
without a path: pyarrow's writer gives none) are translated; an unreadable input file stays
the error it is.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

from tasks.storage.stage_files import StoreError

_REASONS = {
    errno.ENOSPC: "no space left on the store's disk",
    errno.EDQUOT: "the disk quota of the store is exceeded",
    errno.EROFS: "the store is on a read-only file system",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
}


def _errno_of(exc: OSError) -> int | None:
    if exc.errno in _REASONS:
        return exc.errno
    text = str(exc)  # pyarrow's IO errors carry the OS message but no errno
    for code in _REASONS:
        if os.strerror(code) in text:
            return code
    return None


def store_write_error(exc: BaseException, what: str, root: Path) -> StoreError | None:
    """The one-line StoreError for an OSError that means the store cannot be written, naming
    ``what`` (e.g. "stage extract") and the path; None for any other exception."""
    if not isinstance(exc, OSError):
        return None
    code = _errno_of(exc)
    if code is None:
        return None
    path = exc.filename
    if path is not None:
        try:
            Path(path).resolve().relative_to(root.resolve())
        except ValueError:
            return None  # not the store's file: an input that cannot be read
    where = path if path is not None else root
    return StoreError(
        f"{what}: cannot write {where}: {_REASONS[code]}; nothing incomplete was kept "
        "(free space or make the store writable, then rerun)"
    )

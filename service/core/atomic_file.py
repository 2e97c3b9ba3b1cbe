"""Replace a file in one rename, so a reader (or a power cut) sees the old file or the new one, never half.

The temporary file lives in the target folder (a rename across file systems is
not atomic), is created with mode 0o666 so the umask applies as for any new
file, and is removed on every failure.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Callable


def atomic_write(path: str | Path, data: bytes, *, durable: bool = True,
                 check: Callable[[Path], None] | None = None) -> Path:
    """Write ``data`` to ``path`` atomically.

    ``durable`` fsyncs the file before and the folder after the rename (it survives a power cut);
    ``check(temp_path)`` may inspect the written file and raise to keep the old one.
    """
    path = Path(path)
    temp = path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp"
    fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        if check is not None:
            check(temp)
        os.replace(temp, path)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    if durable:
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    return path

"""Files written so that a crash leaves nothing half-written, and output folders that are never clobbered."""

from __future__ import annotations

import os
import uuid
from pathlib import Path

from ace0_core.common.errors import Ace0Error

# --- atomic writes --------------------------------------------------------------------------


def temporary_sibling(path: Path) -> Path:
    """A fresh hidden name next to `path`, so that renaming it onto `path` is atomic."""
    return path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp")


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write `data` to `path` so that readers see the old file or the new one, never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = temporary_sibling(path)
    try:
        # os.open's mode passes through the umask, giving the permissions of a plain open().
        with os.fdopen(os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def atomic_write_text(path: Path | str, text: str) -> None:
    """`atomic_write_bytes` for UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))


def prepare_output_folder(folder: Path, overwrite: bool, resume: bool = False) -> Path:
    """Create `folder`, refusing a non-empty one unless `overwrite` (or `resume`) is given."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise Ace0Error(f"output {folder} exists and is not a folder: choose another --output")
    if folder.is_dir() and any(folder.iterdir()) and not (overwrite or resume):
        raise Ace0Error(f"output folder {folder} is not empty: choose another, or pass --overwrite to write into it")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise Ace0Error(f"cannot create output folder {folder} ({err.strerror}): choose a writable --output") from None
    if not os.access(folder, os.W_OK):
        raise Ace0Error(f"output folder {folder} is not writable: choose a writable --output")
    return folder

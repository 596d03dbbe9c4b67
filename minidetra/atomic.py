"""Writing a file so that a failure never costs the previous one: write beside it, then rename over it.

Every file minidetra writes -- scenes and the manifest (`minidetra.data.io`), checkpoints (`minidetra.checkpoint`),
the evaluation JSON, the README tables (`minidetra.report`), ablation results -- goes through `atomic_write`:
the bytes go to ``<file>.tmp`` beside the file, and only a complete, closed temporary file is renamed over it
(`os.replace`, atomic on one file system) once its bytes are on the disk (`os.fsync`; then the folder's entry),
so that even a power cut leaves the old file or the new one, never a torn one. When anything goes wrong on the
way -- a full disk, no permission, Ctrl-C -- the temporary file is removed and the previous file, if any, stays
as it was.

A failed write is reported as a `WriteError`: one line naming the file and the reason the operating system gave,
e.g. ``runs/a/last.pt: cannot write it (No space left on device); the previous file is kept``.

This module imports only the standard library, so the commands that need no torch can use it.
"""
from __future__ import annotations

import contextlib
import os
import re
from pathlib import Path
from typing import BinaryIO, Iterator

from minidetra.errors import MinidetraError

KEPT = "the previous file is kept"
NOTHING_LEFT = "no partial file is left"


class WriteError(MinidetraError):
    """A file could not be written. `str(err)` is one line: "<file>: cannot write it (<reason>); <what is kept>"."""

    def __init__(self, path: str | os.PathLike, reason: str, kept: str = KEPT):
        self.path, self.reason, self.kept = Path(path), " ".join(str(reason).split()), kept
        super().__init__(f"{self.path}: cannot write it ({self.reason}); {kept}")

    def __reduce__(self):                     # picklable, so that a worker process can report it
        return type(self), (self.path, self.reason, self.kept)


def failure_reason(err: BaseException) -> str:
    """The operating system's words for why a write failed ("No space left on device").

    torch's C++ writer turns the `OSError` of a full disk into a `RuntimeError` ("[enforce fail at
    inline_container.cc:...] . PytorchStreamWriter failed writing file ...") and keeps the `OSError` only as its
    context, so the chain of causes is searched for an `OSError` first; failing that, the first line of the
    message without torch's "[enforce fail at ...]" prefix."""
    seen: BaseException | None = err
    while seen is not None:
        if isinstance(seen, OSError):
            return seen.strerror or str(seen) or type(seen).__name__
        seen = seen.__cause__ or seen.__context__
    first = (str(err).strip().splitlines() or [type(err).__name__])[0]
    return re.sub(r"^\[enforce fail at [^\]]*\]\s*\.?\s*", "", first) or type(err).__name__


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike,
                 failures: tuple[type[BaseException], ...] = ()) -> Iterator[BinaryIO]:
    """Open ``<path>.tmp`` for writing bytes; when the block ends, close it and rename it over `path`.

    Args:
        path: the file to (re)place. Its folder must exist.
        failures: exception types, besides `OSError`, that mean "the write failed" (torch.save's `RuntimeError`).
    Raises:
        WriteError when opening, writing, closing or renaming fails with an `OSError` (or one of `failures`);
        any other exception (a bug, Ctrl-C) propagates as it is. Either way the temporary file is removed and
        `path` is left as it was.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())                          # the bytes on the disk before the name points at them
        os.replace(tmp, path)
        _sync_folder(path.parent)
    except BaseException as err:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        if isinstance(err, (OSError, *failures)):
            raise WriteError(path, failure_reason(err), KEPT if path.exists() else NOTHING_LEFT) from None
        raise


def _sync_folder(folder: Path) -> None:
    """Make the rename itself durable (a power cut right after it keeps the new name). Where a folder cannot be
    opened for that (Windows), the rename is still atomic, only not yet on the disk."""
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


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write `text` (UTF-8) to `path` with `atomic_write`; returns the path. Raises `WriteError`."""
    with atomic_write(path) as f:
        f.write(text.encode("utf-8"))
    return Path(path)

"""A full disk, simulated for tests: a temporary file ("*.tmp") opened for writing takes `limit` bytes and then
fails with ENOSPC, as a real full disk does (the bytes before the failure are on disk: a partial file).

`fill_disk(monkeypatch)` routes `open` and `io.open` (what `pathlib` and `zipfile` use) through it; reads and
other files are untouched. torch.save given a file *name* writes from C++ and cannot be reached this way -- the
tests that need it replace `torch.save` itself."""
from __future__ import annotations

import builtins
import errno
import io
import os
from pathlib import Path
from typing import Callable

NO_SPACE = os.strerror(errno.ENOSPC)          # "No space left on device"


class FullDiskFile(io.FileIO):
    """A file on a disk with `limit` bytes free."""

    def __init__(self, path, mode: str, limit: int):
        super().__init__(path, mode.replace("b", "").replace("t", ""))
        self.left = limit

    def write(self, data) -> int:
        data = bytes(data)
        if len(data) > self.left:
            if self.left:
                super().write(data[:self.left])
                self.left = 0
            raise OSError(errno.ENOSPC, NO_SPACE)
        self.left -= len(data)
        return super().write(data)


def fill_disk(monkeypatch, limit: int = 64,
              match: Callable[[str], bool] = lambda name: name.endswith(".tmp")) -> None:
    """From now on (until the test ends), files whose name `match`es get `limit` free bytes each."""
    real = builtins.open

    def fake_open(file, mode="r", *args, **kwargs):
        if isinstance(file, (str, os.PathLike)) and any(c in mode for c in "wax+") and match(os.fspath(file)):
            raw = FullDiskFile(file, mode, limit)
            if "b" in mode:
                return raw
            return io.TextIOWrapper(io.BufferedWriter(raw), encoding=kwargs.get("encoding") or "utf-8")
        return real(file, mode, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", fake_open)
    monkeypatch.setattr(io, "open", fake_open)


def leftovers(folder) -> list[str]:
    """Temporary files left anywhere under `folder`."""
    return sorted(str(p) for p in Path(folder).rglob("*.tmp"))

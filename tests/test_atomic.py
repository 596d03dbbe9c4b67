"""Atomic writes (minidetra.atomic): a failed or interrupted write keeps the previous file and leaves no temporary
one, and says in one line which file and why; the README writer of minidetra.report goes through it."""
from __future__ import annotations

import errno
import pickle
from pathlib import Path

import pytest

from full_disk import NO_SPACE, fill_disk, leftovers


def test_write_text_atomic_replaces_the_whole_file(tmp_path: Path) -> None:
    from minidetra.atomic import write_text_atomic

    path = tmp_path / "a.json"
    assert write_text_atomic(path, "first ±\n") == path
    write_text_atomic(path, "second\n")
    assert path.read_text(encoding="utf-8") == "second\n" and leftovers(tmp_path) == []


def test_an_interrupted_write_keeps_the_previous_file(tmp_path: Path) -> None:
    from minidetra.atomic import atomic_write

    path = tmp_path / "a.txt"
    path.write_text("old")
    with pytest.raises(KeyboardInterrupt):                    # not a write failure: propagates as it is
        with atomic_write(path) as f:
            f.write(b"half of the new")
            raise KeyboardInterrupt
    assert path.read_text() == "old" and leftovers(tmp_path) == []


def test_the_reason_behind_torchs_runtime_error() -> None:
    """torch's writer hides the full disk's OSError as the context of a RuntimeError; the reason is found there,
    else the message is kept without torch's "[enforce fail at ...]" prefix."""
    from minidetra.atomic import failure_reason

    try:
        try:
            raise OSError(errno.ENOSPC, NO_SPACE)
        except OSError:
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 704 vs 598")
    except RuntimeError as err:
        assert failure_reason(err) == NO_SPACE
    assert failure_reason(RuntimeError("[enforce fail at x.cc:1] . file write failed")) == "file write failed"


def test_errors_cross_process_boundaries() -> None:
    """A worker of `generate-data --workers N` reports its error through pickle: the one-line error must survive
    (DataError(path, problem) could not be unpickled)."""
    from minidetra.atomic import WriteError
    from minidetra.data.io import DataError

    for err in (WriteError("a/b.npz", NO_SPACE), DataError("a/b.npz", "array 'boxes' holds NaN")):
        copy = pickle.loads(pickle.dumps(err))
        assert type(copy) is type(err) and str(copy) == str(err)


def test_report_on_a_full_disk_keeps_the_readme(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture) -> None:
    """`python -m minidetra.report README.md` whose README cannot be written: one line, exit 1, the README as it
    was (it was an OSError traceback)."""
    import minidetra.report as report

    readme = tmp_path / "README.md"
    readme.write_text("# results\n")
    monkeypatch.setattr(report, "refresh", lambda text, folder: text + "| a new table |\n")
    fill_disk(monkeypatch, limit=4, match=lambda name: "README.md" in name)
    assert report.main([str(readme)]) == 1
    assert capsys.readouterr().err == f"error: {readme}: cannot write it ({NO_SPACE}); the previous file is kept\n"
    assert readme.read_text() == "# results\n" and leftovers(tmp_path) == []


def test_the_bytes_reach_the_disk_before_the_rename_and_the_rename_after(tmp_path: Path, monkeypatch) -> None:
    """Without fsync a power cut after the rename could leave the new name on an empty or torn file."""
    import os
    import stat

    import minidetra.atomic as atomic

    events, real_fsync, real_replace = [], os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", "folder" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file"))
        real_fsync(fd)

    def replace(a, b):
        events.append(("replace", Path(b).name))
        real_replace(a, b)

    monkeypatch.setattr(atomic.os, "fsync", fsync)
    monkeypatch.setattr(atomic.os, "replace", replace)
    atomic.write_text_atomic(tmp_path / "a.json", "{}\n")
    assert events == [("fsync", "file"), ("replace", "a.json"), ("fsync", "folder")]

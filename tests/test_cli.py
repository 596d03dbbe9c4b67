"""The command line (SPEC §8): check-data on the bundled data and on damaged copies, generate-data, render."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from minidetra.cli import main
from minidetra.data.handmade import handmade_scene
from minidetra.data.io import MANIFEST_NAME, load_scene, read_manifest, save_scene, scene_seed

ROOT = Path(__file__).resolve().parents[1]
DATA_TINY = ROOT / "data_tiny"


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "minidetra", *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=120)


def _small_copy(dst: Path, per_split: int = 2) -> Path:
    """The first `per_split` scenes of each data_tiny split and a manifest edited to list just those."""
    manifest = read_manifest(DATA_TINY)
    for split, entry in manifest["splits"].items():
        (dst / split).mkdir(parents=True)
        entry["files"] = entry["files"][:per_split]
        entry["num_scenes"] = len(entry["files"])
        for item in entry["files"]:
            shutil.copy(DATA_TINY / split / item["name"], dst / split / item["name"])
    (dst / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1))
    return dst


def _assert_one_error_line(proc: subprocess.CompletedProcess, path: Path, problem: str) -> None:
    assert proc.returncode == 1, proc
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"error: {path}: "), lines[0]
    assert problem in lines[0], lines[0]


def test_check_data_on_data_tiny() -> None:
    proc = _cli("check-data", "data_tiny")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("data_tiny: ok") and "train: " in proc.stdout and "val: " in proc.stdout
    assert proc.stderr == ""


def test_check_data_flipped_bytes_and_deleted_file(tmp_path: Path) -> None:
    copy = _small_copy(tmp_path / "d")
    assert _cli("check-data", str(copy)).returncode == 0
    victim = copy / "val" / "scene_00001.npz"
    data = bytearray(victim.read_bytes())
    data[len(data) // 2: len(data) // 2 + 4] = bytes(b ^ 0xFF for b in data[len(data) // 2: len(data) // 2 + 4])
    victim.write_bytes(bytes(data))
    _assert_one_error_line(_cli("check-data", str(copy)), victim, "checksum mismatch")
    victim.unlink()
    _assert_one_error_line(_cli("check-data", str(copy)), victim, "missing")


def test_check_data_in_process_errors(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["check-data", str(tmp_path)]) == 1
    assert capsys.readouterr().err == f"error: {tmp_path / MANIFEST_NAME}: manifest not found\n"


def test_generate_data_merges_splits_and_reproduces(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "gen"
    assert main(["generate-data", "--split", "train", "--scenes", "2", "--seed", "5", "--out", str(out)]) == 0
    assert main(["generate-data", "--split", "val", "--scenes", "1", "--seed", "6", "--out", str(out)]) == 0
    manifest = read_manifest(out)
    assert {s: e["num_scenes"] for s, e in manifest["splits"].items()} == {"train": 2, "val": 1}
    assert manifest["splits"]["val"]["files"][0]["seed"] == scene_seed(6, "val", 0)
    assert int(load_scene(out / "train" / "scene_00001.npz")["seed"]) == scene_seed(5, "train", 1)
    capsys.readouterr()
    assert main(["check-data", str(out)]) == 0
    # an existing split is not silently replaced ...
    assert main(["generate-data", "--split", "val", "--scenes", "1", "--seed", "6", "--out", str(out)]) == 1
    assert "already exists" in capsys.readouterr().err
    # ... unless asked; --overwrite with the same seed rewrites the very same bytes
    before = (out / "val" / "scene_00000.npz").read_bytes()
    assert main(["generate-data", "--split", "val", "--scenes", "1", "--seed", "6", "--out", str(out),
                 "--overwrite"]) == 0
    assert (out / "val" / "scene_00000.npz").read_bytes() == before
    assert read_manifest(out) == manifest


def test_render_writes_a_png(tmp_path: Path) -> None:
    scene = tmp_path / "s.npz"
    save_scene(scene, handmade_scene(3))
    assert main(["render", str(scene), "--out", str(tmp_path / "s.png")]) == 0
    assert (tmp_path / "s.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["render", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "m.png")]) == 1
    assert not (tmp_path / "m.png").exists()


def test_help_lists_the_commands(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert all(command in text for command in ("generate-data", "check-data", "render"))
    with pytest.raises(SystemExit) as exit_info:
        main(["no-such-command"])
    assert exit_info.value.code == 2


def test_overwrite_interrupted_leaves_the_old_split_and_foreign_files_alone(tmp_path: Path, capsys, monkeypatch) -> None:
    """Ctrl-C during `generate-data --overwrite` keeps the old scenes and manifest (check-data still passes, no
    temporary folder is left); an overwrite that completes drops old scenes the new split no longer has; and a
    scene file the manifest does not list is never replaced or deleted."""
    import minidetra.cli as cli

    out = tmp_path / "gen"
    assert main(["generate-data", "--split", "val", "--scenes", "3", "--seed", "6", "--out", str(out)]) == 0
    old_bytes = {p.name: p.read_bytes() for p in (out / "val").iterdir()}
    old_manifest = read_manifest(out)
    real = cli._generate_one
    calls = {"n": 0}

    def ctrl_c_at_the_second_scene(job):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(job)

    monkeypatch.setattr(cli, "_generate_one", ctrl_c_at_the_second_scene)
    capsys.readouterr()
    assert main(["generate-data", "--split", "val", "--scenes", "4", "--seed", "7", "--out", str(out),
                 "--overwrite"]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in (out / "val").iterdir()} == old_bytes
    assert read_manifest(out) == old_manifest and sorted(p.name for p in out.iterdir()) == [MANIFEST_NAME, "val"]
    assert main(["check-data", str(out)]) == 0
    monkeypatch.setattr(cli, "_generate_one", real)
    assert main(["generate-data", "--split", "val", "--scenes", "2", "--seed", "7", "--out", str(out),
                 "--overwrite"]) == 0                                   # 3 old scenes -> 2 new ones
    assert sorted(p.name for p in (out / "val").iterdir()) == ["scene_00000.npz", "scene_00001.npz"]
    assert main(["check-data", str(out)]) == 0
    stranger = out / "val" / "scene_00099.npz"
    stranger.write_bytes(b"someone else's file")
    capsys.readouterr()
    assert main(["generate-data", "--split", "val", "--scenes", "2", "--seed", "8", "--out", str(out),
                 "--overwrite"]) == 1
    assert "does not list" in capsys.readouterr().err and stranger.read_bytes() == b"someone else's file"


def _error_lines(stderr: str) -> list[str]:
    """stderr without the progress bar; a traceback fails the test."""
    assert "Traceback" not in stderr, stderr
    return [line for line in stderr.splitlines() if line.startswith("error:")]


def test_generate_data_on_a_full_disk_names_the_scene_and_keeps_the_split(tmp_path: Path, capsys,
                                                                           monkeypatch) -> None:
    """The disk fills while the second scene is written (`np.lib.format.write_array` raises ENOSPC after a few
    bytes): one line naming that scene file and the reason (it used to be "error: : No space left on device"),
    the old split and manifest as they were, no temporary file or folder left."""
    import errno

    import numpy as np

    from full_disk import NO_SPACE

    out = tmp_path / "gen"
    assert main(["generate-data", "--split", "val", "--scenes", "2", "--seed", "6", "--out", str(out)]) == 0
    old = {p.name: p.read_bytes() for p in (out / "val").iterdir()}
    old_manifest = (out / MANIFEST_NAME).read_bytes()
    real, calls = np.lib.format.write_array, {"n": 0}

    def disk_fills_in_the_second_scene(fp, array, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 30:                              # a scene has 25 arrays
            fp.write(b"\x93NUMPY\x01")
            raise OSError(errno.ENOSPC, NO_SPACE)
        return real(fp, array, *args, **kwargs)

    monkeypatch.setattr(np.lib.format, "write_array", disk_fills_in_the_second_scene)
    capsys.readouterr()
    assert main(["generate-data", "--split", "val", "--scenes", "3", "--seed", "7", "--out", str(out),
                 "--overwrite"]) == 1
    assert _error_lines(capsys.readouterr().err) == [
        f"error: {out / 'val' / 'scene_00001.npz'}: cannot write it ({NO_SPACE}); {out / 'val'} and "
        f"{out / MANIFEST_NAME} are as they were"]
    assert {p.name: p.read_bytes() for p in (out / "val").iterdir()} == old
    assert (out / MANIFEST_NAME).read_bytes() == old_manifest
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST_NAME, "val"]


def test_generate_data_whose_manifest_cannot_be_written_keeps_the_old_split(tmp_path: Path, capsys,
                                                                             monkeypatch) -> None:
    """The new scenes fit but the manifest does not: the old scenes must not have been replaced already (they
    were: check-data then failed on every checksum)."""
    from full_disk import NO_SPACE, fill_disk, leftovers

    out = tmp_path / "gen"
    assert main(["generate-data", "--split", "val", "--scenes", "2", "--seed", "6", "--out", str(out)]) == 0
    old = {p.name: p.read_bytes() for p in (out / "val").iterdir()}
    old_manifest = (out / MANIFEST_NAME).read_bytes()
    fill_disk(monkeypatch, limit=100, match=lambda name: name.endswith(MANIFEST_NAME + ".tmp"))
    capsys.readouterr()
    assert main(["generate-data", "--split", "val", "--scenes", "2", "--seed", "7", "--out", str(out),
                 "--overwrite"]) == 1
    lines = _error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and lines[0].startswith(f"error: {out / MANIFEST_NAME}: cannot write it ({NO_SPACE})")
    assert {p.name: p.read_bytes() for p in (out / "val").iterdir()} == old
    assert (out / MANIFEST_NAME).read_bytes() == old_manifest and leftovers(out) == []
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST_NAME, "val"]
    assert main(["check-data", str(out)]) == 0

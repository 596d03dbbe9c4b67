"""Scene files and manifests: round trips, every corruption case, seeds, and regenerating bundled scenes."""
from __future__ import annotations

import errno
import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from full_disk import NO_SPACE, fill_disk, leftovers
from minidetra.data.handmade import handmade_scene, write_handmade_data
from minidetra.data.io import (DataError, MANIFEST_NAME, check_data, file_sha256, load_scene, manifest_world,
                               read_manifest, save_scene, scene_seed, validate_scene, write_manifest)
from minidetra.data.schema import FORMAT_VERSION, SCENE_ARRAYS
from minidetra.errors import MinidetraError

DATA_TINY = Path(__file__).resolve().parents[1] / "data_tiny"


@pytest.fixture
def scene_file(tmp_path: Path) -> Path:
    path = tmp_path / "scene.npz"
    save_scene(path, handmade_scene(3))
    return path


def _raw_save(path: Path, scene: dict) -> Path:
    """Write arrays without validation (np.savez), to make broken files."""
    np.savez(path, **scene)
    return path


def _assert_one_line_error(err: pytest.ExceptionInfo, path: Path, *words: str) -> None:
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(str(path) + ": "), message
    for word in words:
        assert word in message, message


# --------------------------------------------------------------------------------------------------------
def test_round_trip_is_exact_and_reproducible(tmp_path: Path) -> None:
    scene = handmade_scene(4)
    sha_a = save_scene(tmp_path / "a.npz", scene)
    sha_b = save_scene(tmp_path / "b.npz", scene)
    assert sha_a == sha_b == file_sha256(tmp_path / "a.npz")             # same scene -> same bytes
    loaded = load_scene(tmp_path / "a.npz")
    assert list(loaded) == list(SCENE_ARRAYS)
    for key, arr in scene.items():
        assert loaded[key].dtype == arr.dtype and loaded[key].shape == arr.shape, key
        np.testing.assert_array_equal(loaded[key], arr)
    with np.load(tmp_path / "a.npz", allow_pickle=False) as plain:      # an ordinary .npz for numpy
        assert sorted(plain.files) == sorted(SCENE_ARRAYS)
        assert zipfile.ZipFile(tmp_path / "a.npz").testzip() is None


def test_validate_reports_the_shape_symbols() -> None:
    sizes = validate_scene(handmade_scene(3, points_per_object=6))
    # hand count: 5 sweeps x (20 ground + 3 objects x 6) points; 5 lanes of 51 + 81 + 81 + 31 + 12 points
    assert sizes == {"P": 5 * (20 + 18), "H": 5, "Tf": 10, "N": 3, "S": 51 + 81 + 81 + 31 + 12, "Ln": 5,
                     "Es": 2, "G": 1}
    assert validate_scene(handmade_scene(0))["N"] == 0


def test_missing_file_and_folder(tmp_path: Path) -> None:
    with pytest.raises(DataError) as err:
        load_scene(tmp_path / "nope.npz")
    _assert_one_line_error(err, tmp_path / "nope.npz", "not found")
    with pytest.raises(DataError) as err:
        load_scene(tmp_path)
    _assert_one_line_error(err, tmp_path, "not a file")


def test_truncated_archive(scene_file: Path) -> None:
    data = scene_file.read_bytes()
    for keep in (len(data) // 2, len(data) - 10, 3):
        scene_file.write_bytes(data[:keep])
        with pytest.raises(DataError) as err:
            load_scene(scene_file)
        _assert_one_line_error(err, scene_file, "corrupt or truncated")


def test_flipped_bytes_are_caught(scene_file: Path) -> None:
    data = bytearray(scene_file.read_bytes())
    info = max(zipfile.ZipFile(scene_file).infolist(), key=lambda i: i.compress_size)    # the points member
    name_len, extra_len = np.frombuffer(bytes(data[info.header_offset + 26:info.header_offset + 30]), "<u2")
    start = info.header_offset + 30 + int(name_len) + int(extra_len) + info.compress_size // 2   # in its data
    for k in range(8):
        data[start + k] ^= 0xFF
    scene_file.write_bytes(bytes(data))
    with pytest.raises(DataError) as err:
        load_scene(scene_file)
    _assert_one_line_error(err, scene_file, "corrupt")


def test_not_an_archive(tmp_path: Path) -> None:
    path = tmp_path / "plain.npz"
    np.save(path.with_suffix(".npy"), np.zeros(3))
    shutil.move(path.with_suffix(".npy"), path)
    with pytest.raises(DataError) as err:
        load_scene(path)
    _assert_one_line_error(err, path, "not an .npz")
    path.write_bytes(b"hello, not a scene at all")
    with pytest.raises(DataError) as err:
        load_scene(path)
    _assert_one_line_error(err, path, "not a minidetra scene", "corrupt")
    assert "pickle" not in str(err.value)                      # numpy's advice (allow_pickle) is not ours


def test_pickled_arrays_are_refused(tmp_path: Path) -> None:
    scene = handmade_scene(2)
    scene["points"] = np.array([object()], dtype=object)
    path = _raw_save(tmp_path / "pickle.npz", scene)
    with pytest.raises(DataError) as err:
        load_scene(path)
    _assert_one_line_error(err, path, "not a minidetra scene", "'points'", "Python objects")
    assert "allow_pickle" not in str(err.value)                # never advise loading it with pickles on


def test_a_header_declaring_an_absurd_shape_is_refused_unread(tmp_path: Path) -> None:
    """A few bytes of `.npy` header can declare 10^10 x 4 points (160 GB): the declared size is capped before
    numpy allocates anything (it used to raise numpy's _ArrayMemoryError)."""
    path = tmp_path / "huge.npz"
    scene = handmade_scene(2)
    with zipfile.ZipFile(path, "w") as zf:
        for key, arr in scene.items():
            with zf.open(key + ".npy", "w") as member:
                if key == "points":
                    np.lib.format.write_array_header_1_0(
                        member, {"descr": "<f4", "fortran_order": False, "shape": (10 ** 10, 4)})
                    member.write(b"\0" * 64)
                else:
                    np.lib.format.write_array(member, arr)
    with pytest.raises(DataError) as err:
        load_scene(path)
    _assert_one_line_error(err, path, "'points'", "(10000000000, 4)", "MiB")


def _broken(kind: str) -> tuple[dict, tuple[str, ...]]:
    scene = handmade_scene(3)
    if kind == "missing array":
        del scene["heights"]
        return scene, ("missing", "heights")
    if kind == "unexpected array":
        scene["colour"] = np.zeros(3)
        return scene, ("unexpected", "colour")
    if kind == "wrong dtype":
        scene["points"] = scene["points"].astype(np.float64)
        return scene, ("points", "float64", "float32")
    if kind == "wrong ndim":
        scene["boxes"] = scene["boxes"][None]
        return scene, ("boxes", "(N, 5)")
    if kind == "wrong width":
        scene["points"] = scene["points"][:, :3].copy()
        return scene, ("points", "(P, 4)")
    if kind == "inconsistent N":
        scene["history"] = scene["history"][:2].copy()
        return scene, ("N = 2", "N = 3")
    if kind == "wrong H":
        scene["ego_past"] = scene["ego_past"][:4].copy()
        return scene, ("ego_past", "H = 4", "expected 5")
    if kind == "bad version":
        scene["format_version"] = np.array(FORMAT_VERSION + 1, np.int32)
        return scene, ("format version 2", "reads version 1")
    if kind == "lane offsets":
        scene["lane_offsets"] = scene["lane_offsets"].copy()
        scene["lane_offsets"][-1] -= 1
        return scene, ("lane_offsets",)
    if kind == "successor out of range":
        scene["lane_successors"] = np.array([[0, 5]], np.int32)
        return scene, ("lane_successors", "[0, 4]")
    if kind == "neighbour out of range":
        scene["lane_left"] = np.array([1, -2, -1, -1, -1], np.int32)
        return scene, ("lane_left",)
    if kind == "behaviour out of range":
        scene["behaviour"] = np.array([0, 9, 2], np.int8)
        return scene, ("behaviour",)
    if kind == "nan":
        scene["futures"] = scene["futures"].copy()
        scene["futures"][1, 3, 0] = np.nan
        return scene, ("futures", "NaN")
    if kind == "absurd value":                     # finite, but its square is inf in float32
        scene["boxes"] = scene["boxes"].copy()
        scene["boxes"][0, 2] = 3e38
        return scene, ("'boxes'", "3e+38", "beyond")
    if kind == "repeated id":
        scene["object_id"] = np.array([4, 4, 5], np.int32)
        return scene, ("object_id",)
    if kind == "unsorted points":
        scene["points"] = scene["points"][::-1].copy()
        return scene, ("sorted",)
    raise AssertionError(kind)


BROKEN = ["missing array", "unexpected array", "wrong dtype", "wrong ndim", "wrong width", "inconsistent N",
          "wrong H", "bad version", "lane offsets", "successor out of range", "neighbour out of range",
          "behaviour out of range", "nan", "absurd value", "repeated id", "unsorted points"]


@pytest.mark.parametrize("kind", BROKEN)
def test_bad_contents_name_the_file_and_problem(tmp_path: Path, kind: str) -> None:
    scene, words = _broken(kind)
    path = _raw_save(tmp_path / "bad.npz", scene)
    with pytest.raises(DataError) as err:
        load_scene(path)
    _assert_one_line_error(err, path, *words)
    with pytest.raises(DataError):                                     # and the writer refuses it too
        save_scene(tmp_path / "never.npz", scene)
    assert not (tmp_path / "never.npz").exists()


# --------------------------------------------------------------------------------------------------------
def test_scene_seeds() -> None:
    by_hand = np.random.SeedSequence([3, 1, 7]).generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)
    assert scene_seed(3, "val", 7) == int(by_hand)
    seeds = {scene_seed(b, s, i) for b in (0, 1) for s in ("train", "val", "test") for i in range(20)}
    assert len(seeds) == 2 * 3 * 20                                     # all distinct
    assert all(0 <= s < 2 ** 63 for s in seeds)
    with pytest.raises(ValueError):
        scene_seed(0, "holdout", 0)


def test_manifest_round_trip_and_errors(tmp_path: Path) -> None:
    root = write_handmade_data(tmp_path / "d", {"train": 3, "val": 2}, base_seed=4)
    manifest = read_manifest(root)
    write_manifest(tmp_path, manifest)
    assert read_manifest(tmp_path) == manifest == json.loads((root / MANIFEST_NAME).read_text())
    assert manifest_world(manifest).roi_half == 25.6
    assert [f["seed"] for f in manifest["splits"]["val"]["files"]] == [scene_seed(4, "val", i) for i in range(2)]

    def broken(edit) -> str:
        bad = json.loads(json.dumps(manifest))
        edit(bad)
        (tmp_path / MANIFEST_NAME).write_text(json.dumps(bad))
        with pytest.raises(DataError) as err:
            read_manifest(tmp_path)
        _assert_one_line_error(err, tmp_path / MANIFEST_NAME)
        return str(err.value)

    assert "format version" in broken(lambda m: m.update(format_version=99))
    assert "seed" in broken(lambda m: m["splits"]["train"]["files"][1].update(seed=12))
    assert "num_scenes" in broken(lambda m: m["splits"]["train"].update(num_scenes=5))
    assert "unknown config keys" in broken(lambda m: m["generator"]["world"].update(colour=1))
    assert "unknown split" in broken(lambda m: m["splits"].update(extra=m["splits"]["val"]))
    (tmp_path / MANIFEST_NAME).write_text("{not json")
    with pytest.raises(DataError, match="not valid JSON"):
        read_manifest(tmp_path)
    with pytest.raises(DataError, match="manifest not found"):
        read_manifest(tmp_path / "elsewhere")


def test_manifest_values_must_have_their_json_types(tmp_path: Path) -> None:
    """ "1" and true are not version 1 (they read "version 1; this code reads version 1" or passed), and a world
    setting "5" is not the number 5 (it later failed as "H = 5, expected 5")."""
    root = write_handmade_data(tmp_path / "d", {"val": 1})
    manifest = json.loads((root / MANIFEST_NAME).read_text())

    def message(edit) -> str:
        bad = json.loads(json.dumps(manifest))
        edit(bad)
        (root / MANIFEST_NAME).write_text(json.dumps(bad))
        with pytest.raises(DataError) as err:
            read_manifest(root)
        _assert_one_line_error(err, root / MANIFEST_NAME)
        return str(err.value)

    assert "format_version is '1' (a string), not an integer" in message(lambda m: m.update(format_version="1"))
    assert "format_version is True (a boolean)" in message(lambda m: m.update(format_version=True))
    msg = message(lambda m: m["generator"]["world"].update(num_sweeps="5"))
    assert "world.num_sweeps is '5', a string; expected an integer" in msg
    assert "bad base_seed" in message(lambda m: m["splits"]["val"].update(base_seed=False))


def test_a_deeply_nested_manifest_is_one_line(tmp_path: Path) -> None:
    (tmp_path / MANIFEST_NAME).write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(DataError) as err:                    # was a RecursionError traceback
        read_manifest(tmp_path)
    _assert_one_line_error(err, tmp_path / MANIFEST_NAME, "nested too deeply")


# --------------------------------------------------------------------------------------------------------
# A full disk: one line naming the file, the previous file kept, no temporary file left
# --------------------------------------------------------------------------------------------------------
def _assert_write_failed(err: pytest.ExceptionInfo, path: Path) -> None:
    _assert_one_line_error(err, path, "cannot write it", NO_SPACE)


def test_a_full_disk_keeps_the_previous_scene(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "scene.npz"
    save_scene(path, handmade_scene(2))
    before = path.read_bytes()
    fill_disk(monkeypatch, limit=1000)
    with pytest.raises(MinidetraError) as err:                  # was an OSError naming no file
        save_scene(path, handmade_scene(3))
    _assert_write_failed(err, path)
    assert "previous file is kept" in str(err.value)
    assert path.read_bytes() == before and leftovers(tmp_path) == []


def test_a_failing_array_write_leaves_no_partial_scene(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real = np.lib.format.write_array

    def write_then_fail(fp, array, *args, **kwargs):
        if array.ndim == 2 and array.shape[1] == 4:             # the points: a few bytes, then the disk is full
            fp.write(b"\x93NUMPY")
            raise OSError(errno.ENOSPC, NO_SPACE)
        return real(fp, array, *args, **kwargs)

    monkeypatch.setattr(np.lib.format, "write_array", write_then_fail)
    with pytest.raises(MinidetraError) as err:
        save_scene(tmp_path / "new.npz", handmade_scene(1))
    _assert_write_failed(err, tmp_path / "new.npz")
    assert "no partial file is left" in str(err.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_full_disk_keeps_the_previous_manifest(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root = write_handmade_data(tmp_path / "d", {"val": 2})
    before = (root / MANIFEST_NAME).read_bytes()
    manifest = read_manifest(root)
    manifest["splits"]["val"]["base_seed"] = 0
    fill_disk(monkeypatch, limit=100)
    with pytest.raises(MinidetraError) as err:
        write_manifest(root, manifest)
    _assert_write_failed(err, root / MANIFEST_NAME)
    assert (root / MANIFEST_NAME).read_bytes() == before and leftovers(root) == []


# --------------------------------------------------------------------------------------------------------
@pytest.fixture
def folder(tmp_path: Path) -> Path:
    return write_handmade_data(tmp_path / "data", {"train": 4, "val": 2})


def test_check_data_summary(folder: Path) -> None:
    summary = check_data(folder)
    assert summary["splits"]["train"]["scenes"] == 4
    assert summary["splits"]["train"]["objects"] == 0 + 1 + 2 + 3                   # scene i holds i % 6
    assert summary["splits"]["val"]["points"] == sum(len(handmade_scene(i)["points"]) for i in range(2))
    assert summary["bytes"] == sum(p.stat().st_size for p in folder.rglob("*.npz"))


def test_check_data_flipped_byte(folder: Path) -> None:
    path = folder / "train" / "scene_00002.npz"
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(DataError) as err:
        check_data(folder)
    _assert_one_line_error(err, path, "checksum mismatch")


def test_check_data_missing_and_unlisted(folder: Path) -> None:
    extra = folder / "val" / "scene_00007.npz"
    shutil.copy(folder / "val" / "scene_00000.npz", extra)
    with pytest.raises(DataError) as err:
        check_data(folder)
    _assert_one_line_error(err, extra, "not listed")
    extra.unlink()
    upper = folder / "val" / "scene_00004.NPZ"                # any letter case is a scene file
    shutil.copy(folder / "val" / "scene_00000.npz", upper)
    with pytest.raises(DataError) as err:
        check_data(folder)
    _assert_one_line_error(err, upper, "not listed")
    upper.unlink()
    tmp = folder / "val" / "scene_00001.npz.tmp"             # left by an interrupted write
    tmp.write_bytes(b"half a scene")
    with pytest.raises(DataError) as err:
        check_data(folder)
    _assert_one_line_error(err, tmp, "temporary file")
    tmp.unlink()
    killed = folder / ".val.generating-123"                  # a generate-data killed before its clean-up
    killed.mkdir()
    shutil.copy(folder / "val" / "scene_00000.npz", killed / "scene_00000.npz")
    with pytest.raises(DataError) as err:
        check_data(folder)
    _assert_one_line_error(err, killed, "interrupted generate-data")
    shutil.rmtree(killed)
    (folder / "train" / "scene_00001.npz").unlink()
    with pytest.raises(DataError) as err:
        check_data(folder)
    _assert_one_line_error(err, folder / "train" / "scene_00001.npz", "missing")


def test_check_data_content_behind_a_valid_checksum(folder: Path) -> None:
    """A file whose checksum was updated but whose contents are wrong is still caught."""
    manifest = read_manifest(folder)
    path = folder / "val" / "scene_00001.npz"
    manifest["splits"]["val"]["files"][1]["sha256"] = save_scene(path, handmade_scene(1, seed=5))
    write_manifest(folder, manifest)
    with pytest.raises(DataError) as err:
        check_data(folder)
    _assert_one_line_error(err, path, "scene seed 5")
    np.savez(path, **_broken("wrong dtype")[0])
    manifest["splits"]["val"]["files"][1]["sha256"] = file_sha256(path)
    write_manifest(folder, manifest)
    with pytest.raises(DataError) as err:
        check_data(folder)
    _assert_one_line_error(err, path, "dtype")


# --------------------------------------------------------------------------------------------------------
def test_regeneration_reproduces_bundled_scenes(tmp_path: Path) -> None:
    """data_tiny's seeds + settings in its manifest regenerate its scenes bit for bit (first and last per split)."""
    from minidetra.sim import generate_scene

    manifest = read_manifest(DATA_TINY)
    world = manifest_world(manifest)
    assert set(manifest["splits"]) >= {"train", "val"}
    for split, entry in manifest["splits"].items():
        for item in (entry["files"][0], entry["files"][-1]):
            fresh = generate_scene(item["seed"], world)
            sha = save_scene(tmp_path / item["name"], fresh)
            bundled = load_scene(DATA_TINY / split / item["name"])
            for key in SCENE_ARRAYS:
                np.testing.assert_array_equal(fresh[key], bundled[key], err_msg=f"{split}/{item['name']}: {key}")
            assert sha == item["sha256"], f"{split}/{item['name']}: same arrays but different bytes"

"""Reading, writing and checking scenes and the data manifest (the on-disk format of SPEC §5).

The paper trains on Argoverse 2 / Waymo logs; minidetra bundles scenes of its toy world instead (SPEC §5).
This module is the only place that touches the files:

* `save_scene` / `load_scene`: one scene = one compressed `.npz` archive holding exactly the arrays of
  `minidetra.data.schema.SCENE_ARRAYS` (no pickles). Loading validates everything and raises `DataError`
  with a one-line message "<file>: <problem>" -- nothing is silently skipped or repaired. Each member's
  `.npy` header is read first, so a file declaring more than `MAX_SCENE_BYTES` or Python objects is refused
  before any of its data is read.
* `manifest.json` (one per data folder) records the format version, the generator settings
  (`dataclasses.asdict(WorldConfig)`), and per split its base seed and, for each scene file, its name, scene
  seed and sha256. `check_data` verifies a whole folder against it.

Layout of a data folder::

    DIR/manifest.json
    DIR/train/scene_00000.npz ...
    DIR/val/scene_00000.npz ...

Scene seeds. Scene `i` of split `s` with base seed `b` is generated from
`scene_seed(b, s, i) = SeedSequence([b, SPLITS.index(s), i]).generate_state(1, uint64)[0] >> 1` (63 bits, so it
fits the int64 `seed` array). The seed of a scene never depends on how many scenes are generated, so a larger
split made with the same base seed starts with exactly the scenes of a smaller one.

Differences from `np.savez_compressed`: the archive is the same kind (a deflated zip of `.npy` files that
`np.load` reads), but written with fixed zip timestamps so that the same scene always gives the same bytes
(numpy stamps each member with the current time, which would make checksums irreproducible). Every file is
written with `minidetra.atomic.atomic_write`: a full disk raises a one-line `WriteError` naming the file and
leaves the previous file and no temporary one.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import typing
import zipfile
import zlib
from pathlib import Path
from typing import IO, Any, Mapping

import numpy as np

from minidetra.atomic import atomic_write, write_text_atomic
from minidetra.config import WorldConfig, from_dict
from minidetra.data.schema import (BEHAVIOURS, BOUNDARY_NAMES, FIXED_SIZES, FORMAT_VERSION, MAX_ABS_VALUE,
                                   MAX_SCENE_BYTES, SCENE_ARRAYS)
from minidetra.errors import MinidetraError

MANIFEST_NAME = "manifest.json"
SPLITS = ("train", "val", "test")
SIMULATOR = "minidetra.sim.generate_scene"
CONVERTERS = ("minidetra.data.av2_convert",)        # real data: Argoverse 2 Sensor logs (convert-av2)
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)      # fixed member timestamp -> reproducible bytes


class DataError(MinidetraError):
    """A problem with a data file. `str(err)` is one line: "<file>: <problem>"."""

    def __init__(self, path: str | os.PathLike, problem: str):
        self.path = str(path)
        self.problem = " ".join(str(problem).split())    # force a single line
        super().__init__(f"{self.path}: {self.problem}")

    def __reduce__(self):                                 # picklable, so that a worker process can report it
        return type(self), (self.path, self.problem)


# ------------------------------------------------------------------------------------------------------------
# Seeds and names
# ------------------------------------------------------------------------------------------------------------
def scene_seed(base_seed: int, split: str, index: int) -> int:
    """The simulator seed of scene `index` of `split` (deterministic, see the module docstring)."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {SPLITS}")
    if base_seed < 0 or index < 0:
        raise ValueError(f"base_seed and index must be >= 0, got {base_seed} and {index}")
    state = np.random.SeedSequence([base_seed, SPLITS.index(split), index]).generate_state(1, dtype=np.uint64)
    return int(state[0] >> np.uint64(1))


def scene_file_name(index: int) -> str:
    return f"scene_{index:05d}.npz"


def file_sha256(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# ------------------------------------------------------------------------------------------------------------
# Validating one scene
# ------------------------------------------------------------------------------------------------------------
def _dim_spec(dim: Any) -> tuple[str | None, int]:
    """'N' -> ('N', 0); 'Ln+1' -> ('Ln', 1); 4 -> (None, 4)."""
    if isinstance(dim, int):
        return None, dim
    symbol, _, plus = dim.partition("+")
    return symbol, int(plus or 0)


def validate_scene(scene: Mapping[str, Any], name: str | os.PathLike = "<scene>",
                   sizes: Mapping[str, int] | None = None) -> dict[str, int]:
    """Check a scene dict against the schema; return the sizes of its shape symbols (N, P, Ln, ...).

    `sizes` fixes symbols that the data settings determine (default `FIXED_SIZES`: H = 5 sweeps, Tf = 10
    waypoints). Raises `DataError(name, problem)` on the first problem found.
    """
    fixed = dict(FIXED_SIZES if sizes is None else sizes)
    # The version first: another version may legitimately hold other arrays.
    version = scene.get("format_version")
    if version is not None:
        v = np.asarray(version)
        if v.shape != () or v.dtype.kind not in "iu":
            raise DataError(name, f"format_version is not an integer scalar (dtype {v.dtype}, shape {v.shape})")
        if int(v) != FORMAT_VERSION:
            raise DataError(name, f"format version {int(v)}; this code reads version {FORMAT_VERSION}")
    missing = [k for k in SCENE_ARRAYS if k not in scene]
    if missing:
        raise DataError(name, f"missing arrays {missing}")
    unexpected = sorted(set(scene) - set(SCENE_ARRAYS))
    if unexpected:
        raise DataError(name, f"unexpected arrays {unexpected}")

    seen: dict[str, tuple[int, str]] = {}            # symbol -> (size, array that set it)
    for key, (dtype, shape, _) in SCENE_ARRAYS.items():
        arr = scene[key]
        if not isinstance(arr, np.ndarray):
            raise DataError(name, f"array '{key}' is a {type(arr).__name__}, not a numpy array")
        if arr.dtype != dtype:
            raise DataError(name, f"array '{key}' has dtype {arr.dtype}, expected {dtype}")
        expected = "(" + ", ".join(str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"
        if arr.ndim != len(shape):
            raise DataError(name, f"array '{key}' has shape {arr.shape}, expected {expected}")
        for axis, dim in enumerate(shape):
            symbol, offset = _dim_spec(dim)
            if symbol is None:
                if arr.shape[axis] != offset:
                    raise DataError(name, f"array '{key}' has shape {arr.shape}, expected {expected}")
                continue
            size = arr.shape[axis] - offset
            if symbol in fixed and size != fixed[symbol]:
                raise DataError(name, f"array '{key}' has {symbol} = {size}, expected {fixed[symbol]}")
            if symbol in seen and seen[symbol][0] != size:
                raise DataError(name, f"array '{key}' has shape {arr.shape} ({symbol} = {size}) but array "
                                      f"'{seen[symbol][1]}' has {symbol} = {seen[symbol][0]}")
            seen.setdefault(symbol, (size, key))
    sym = {s: v for s, (v, _) in seen.items()}
    _check_contents(scene, name, sym)
    return sym


def _check_contents(scene: Mapping[str, np.ndarray], name: str | os.PathLike, sym: dict[str, int]) -> None:
    """Value checks: finite floats of plausible size, consistent lane offsets, indices in range, sorted sweep
    times."""
    for key, (dtype, _, _) in SCENE_ARRAYS.items():
        if dtype.kind == "f" and not np.all(np.isfinite(scene[key])):
            raise DataError(name, f"array '{key}' holds NaN or infinite values")
        if dtype.kind == "f" and scene[key].size and np.abs(scene[key]).max() > MAX_ABS_VALUE:
            raise DataError(name, f"array '{key}' holds {float(np.abs(scene[key]).max()):.3g}, beyond the "
                                  f"+-{MAX_ABS_VALUE:g} that any scene value may reach")
    num_lanes, num_lane_points = sym["Ln"], sym["S"]
    offsets = scene["lane_offsets"]
    if num_lanes < 0:
        raise DataError(name, "array 'lane_offsets' is empty (it needs Ln + 1 >= 1 entries)")
    if offsets[0] != 0 or offsets[-1] != num_lane_points:
        raise DataError(name, f"lane_offsets must run from 0 to S = {num_lane_points}, "
                              f"got {int(offsets[0])} ... {int(offsets[-1])}")
    if np.any(np.diff(offsets) < 2):
        lane = int(np.argmax(np.diff(offsets) < 2))
        raise DataError(name, f"lane {lane} has fewer than 2 centreline points (lane_offsets not increasing)")
    ranges = {  # array: (low, high) allowed, inclusive low, exclusive high
        "lane_successors": (0, num_lanes), "lane_left": (-1, num_lanes), "lane_right": (-1, num_lanes),
        "behaviour": (0, len(BEHAVIOURS)), "lane_boundary": (0, len(BOUNDARY_NAMES)),
    }
    for key, (low, high) in ranges.items():
        arr = scene[key]
        if arr.size and (arr.min() < low or arr.max() >= high):
            raise DataError(name, f"array '{key}' has values in [{int(arr.min())}, {int(arr.max())}], "
                                  f"allowed [{low}, {high - 1}]")
    if scene["num_points"].size and scene["num_points"].min() < 0:
        raise DataError(name, "array 'num_points' has negative counts")
    if np.unique(scene["object_id"]).size != scene["object_id"].size:
        raise DataError(name, "array 'object_id' has repeated ids")
    if np.any(np.diff(scene["points"][:, 3]) < 0):
        raise DataError(name, "points are not sorted by sweep time (column t)")


# ------------------------------------------------------------------------------------------------------------
# One scene on disk
# ------------------------------------------------------------------------------------------------------------
def save_scene(path: str | os.PathLike, scene: Mapping[str, np.ndarray]) -> str:
    """Validate `scene` and write it as a compressed `.npz`; return the file's sha256 (hex).

    Same scene -> same bytes (fixed member timestamps, fixed member order). The file is written to a
    temporary name and renamed (`atomic_write`), so an interrupted or failed write never leaves a half-written
    `.npz` behind; a full disk raises `WriteError` naming the file.
    """
    path = Path(path)
    validate_scene(scene, path)
    with atomic_write(path) as f, zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key in SCENE_ARRAYS:
            info = zipfile.ZipInfo(key + ".npy", date_time=_ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, scene[key], allow_pickle=False)
    return file_sha256(path)


def load_scene(path: str | os.PathLike, sizes: Mapping[str, int] | None = None) -> dict[str, np.ndarray]:
    """Load and validate one scene file; returns {array name: numpy array} (see `SCENE_ARRAYS`).

    Raises `DataError("<file>", "<problem>")` for a missing file, a file that is not a scene archive, a
    truncated or corrupt archive, arrays declaring more than `MAX_SCENE_BYTES` or holding Python objects,
    missing or unexpected arrays, a wrong dtype or shape, inconsistent sizes across arrays, out-of-range
    indices or values, or a format version this code does not read. `sizes` as in `validate_scene`.
    """
    path = Path(path)
    if not path.exists():
        raise DataError(path, "file not found")
    if not path.is_file():
        raise DataError(path, "not a file")
    try:
        scene = _read_archive(path)
    except DataError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError) as err:
        raise DataError(path, f"corrupt or truncated archive ({type(err).__name__}: {err})") from None
    validate_scene(scene, path, sizes)
    return scene


def _read_archive(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a scene archive, as `np.load` would give them, but every member's `.npy` header is checked
    first: no member may hold Python objects (numpy would refuse them with advice to unpickle, which would run
    code from the file) and all together may declare at most `MAX_SCENE_BYTES` (a header is a few bytes; the
    array it declares is allocated before its data is read)."""
    with open(path, "rb") as f:
        if f.read(6) == b"\x93NUMPY":
            raise DataError(path, "not an .npz archive (a single .npy array); not a minidetra scene")
    if not zipfile.is_zipfile(path):
        raise DataError(path, "not a minidetra scene (not a zip archive: another kind of file, or corrupt or "
                              "truncated)")
    with zipfile.ZipFile(path) as zf:
        members = zf.infolist()
        declared = 0
        for info in members:
            if not info.filename.endswith(".npy"):
                raise DataError(path, f"not a minidetra scene (archive member {info.filename!r} is not a .npy array)")
            key = info.filename[:-4]
            with zf.open(info) as member:
                shape, dtype = _npy_header(member)
            if dtype.hasobject:
                raise DataError(path, f"not a minidetra scene (array '{key}' holds Python objects, which are never "
                                      f"unpickled)")
            declared += math.prod(shape) * dtype.itemsize
            if declared > MAX_SCENE_BYTES:
                raise DataError(path, f"array '{key}' declares shape {shape} of {dtype}: the arrays would take more "
                                      f"than the {MAX_SCENE_BYTES / 2 ** 20:.0f} MiB a scene may hold; not read")
        scene = {}
        for info in members:                         # reads (and CRC-checks) every member
            with zf.open(info) as member:
                scene[info.filename[:-4]] = np.lib.format.read_array(member, allow_pickle=False)
        return scene


def _npy_header(member: IO[bytes]) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) from a `.npy` header, without reading the data. Raises ValueError for a damaged header."""
    version = np.lib.format.read_magic(member)
    if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(member)
    elif version == (2, 0):
        shape, _, dtype = np.lib.format.read_array_header_2_0(member)
    else:
        raise ValueError(f".npy format version {version}, expected 1.0 or 2.0")
    return shape, dtype


# ------------------------------------------------------------------------------------------------------------
# The manifest
# ------------------------------------------------------------------------------------------------------------
def new_manifest(world: WorldConfig, converter: str | None = None) -> dict:
    """An empty manifest for data simulated with `world` -- or, with `converter` (one of CONVERTERS), converted
    from real logs, `world` then giving the settings the conversion used (RoI, sweeps, future steps)."""
    made_by = {"simulator": SIMULATOR} if converter is None else {"converter": converter}
    return {"format_version": FORMAT_VERSION, "generator": {**made_by, "world": dataclasses.asdict(world)},
            "splits": {}}


def manifest_world(manifest: Mapping[str, Any]) -> WorldConfig:
    """The `WorldConfig` that generated the data of a (validated) manifest."""
    return from_dict(WorldConfig, manifest["generator"]["world"])


def world_sizes(world: WorldConfig) -> dict[str, int]:
    """Shape symbols fixed by the generator settings: H sweeps and Tf future waypoints."""
    return {"H": world.num_sweeps, "Tf": world.future_steps}


def manifest_text(root: str | os.PathLike, manifest: Mapping[str, Any]) -> str:
    """Validate a manifest and return the text of `root/manifest.json`; raises `DataError`."""
    _validate_manifest(manifest, Path(root) / MANIFEST_NAME)
    return json.dumps(manifest, indent=1) + "\n"


def write_manifest(root: str | os.PathLike, manifest: Mapping[str, Any]) -> Path:
    """Validate and write `root/manifest.json` atomically (`write_text_atomic`); returns its path."""
    return write_text_atomic(Path(root) / MANIFEST_NAME, manifest_text(root, manifest))


def read_manifest(root: str | os.PathLike) -> dict:
    """Read and validate `root/manifest.json` (structure, version, settings, seeds); raises `DataError`."""
    path = Path(root) / MANIFEST_NAME
    if not path.is_file():
        raise DataError(path, "manifest not found")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DataError(path, f"not valid JSON ({err})") from None
    except RecursionError:
        raise DataError(path, "not a minidetra manifest (JSON nested too deeply to read)") from None
    _validate_manifest(manifest, path)
    return manifest


def _validate_manifest(manifest: Any, path: Path) -> None:
    def need(cond: bool, problem: str) -> None:
        if not cond:
            raise DataError(path, problem)

    need(isinstance(manifest, dict), "manifest is not a JSON object")
    need(set(manifest) == {"format_version", "generator", "splits"},
         f"manifest keys {sorted(manifest)}, expected ['format_version', 'generator', 'splits']")
    version = manifest["format_version"]
    need(type(version) is int, f"format_version is {version!r} (a {_json_type(version)}), not an integer")
    need(version == FORMAT_VERSION, f"format version {version}; this code reads version {FORMAT_VERSION}")
    gen = manifest["generator"]
    need(isinstance(gen, dict) and isinstance(gen.get("world"), dict), "generator settings missing")
    made_by = {k: v for k, v in gen.items() if k != "world"}
    need(made_by == {"simulator": SIMULATOR} or (set(made_by) == {"converter"} and made_by["converter"] in CONVERTERS),
         f"unknown generator {made_by} (expected simulator {SIMULATOR!r} or a converter of {list(CONVERTERS)})")
    try:
        from_dict(WorldConfig, gen["world"])
    except (TypeError, ValueError) as err:
        raise DataError(path, f"bad generator settings ({err})") from None
    hints = typing.get_type_hints(WorldConfig)
    for key, value in gen["world"].items():          # JSON numbers as the fields' types ("5" is not an int)
        want = hints[key]
        need(type(value) is want or (want is float and type(value) is int),
             f"bad generator settings (world.{key} is {value!r}, a {_json_type(value)}; expected "
             f"{'a number' if want is float else 'an integer'})")
    need(isinstance(manifest["splits"], dict), "'splits' is not an object")
    for split, entry in manifest["splits"].items():
        need(split in SPLITS, f"unknown split {split!r}")
        need(isinstance(entry, dict) and set(entry) == {"base_seed", "num_scenes", "files"},
             f"split '{split}' needs exactly base_seed, num_scenes, files")
        need(type(entry["base_seed"]) is int and entry["base_seed"] >= 0, f"split '{split}': bad base_seed")
        need(isinstance(entry["files"], list) and type(entry["num_scenes"]) is int
             and entry["num_scenes"] == len(entry["files"]),
             f"split '{split}': num_scenes = {entry['num_scenes']} but {len(entry['files'])} files are listed")
        for index, item in enumerate(entry["files"]):
            need(isinstance(item, dict) and set(item) == {"name", "seed", "sha256"},
                 f"split '{split}' file {index}: needs exactly name, seed, sha256")
            need(item["name"] == scene_file_name(index),
                 f"split '{split}' file {index}: name {item['name']!r}, expected {scene_file_name(index)!r}")
            need(type(item["seed"]) is int and item["seed"] == scene_seed(entry["base_seed"], split, index),
                 f"split '{split}' file {item['name']}: seed does not derive from base seed {entry['base_seed']}")
            need(isinstance(item["sha256"], str) and len(item["sha256"]) == 64, f"{item['name']}: bad sha256")


def _json_type(value: Any) -> str:
    """The JSON name of a parsed value's type, for messages ("string", "boolean", ...)."""
    names = {bool: "boolean", int: "integer", float: "number", str: "string", list: "array", dict: "object"}
    return names.get(type(value), "null" if value is None else type(value).__name__)


# ------------------------------------------------------------------------------------------------------------
# A whole data folder
# ------------------------------------------------------------------------------------------------------------
def check_data(root: str | os.PathLike, verify_contents: bool = True) -> dict:
    """Verify a data folder against its manifest; return a summary; raise `DataError` on the first problem.

    Checks: the manifest (structure, version, settings, seed derivation); that no `.npz` under `root` (in any
    letter case) is unlisted and no temporary file of an interrupted write is left; for each listed file that it
    exists, that its sha256 matches, and (with `verify_contents`) that it loads and validates and carries the
    manifest's seed.

    Returns {"root", "format_version", "bytes", "splits": {split: {"scenes", "objects", "points"}}}.
    """
    root = Path(root)
    if not root.is_dir():
        raise DataError(root, "data folder not found")
    manifest = read_manifest(root)
    sizes = world_sizes(manifest_world(manifest))
    listed = {root / split / item["name"] for split, entry in manifest["splits"].items()
              for item in entry["files"]}
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        name = path.name.lower()
        if ".generating-" in path.parent.name:
            raise DataError(path.parent, "left behind by an interrupted generate-data; delete this folder")
        if name.endswith(".tmp"):
            raise DataError(path, "temporary file left by an interrupted write; delete it")
        if name.endswith(".npz") and path not in listed:
            raise DataError(path, f"scene file not listed in {MANIFEST_NAME}")
    summary: dict[str, Any] = {"root": str(root), "format_version": manifest["format_version"], "bytes": 0,
                               "splits": {}}
    for split, entry in manifest["splits"].items():
        objects = points = 0
        for item in entry["files"]:
            path = root / split / item["name"]
            if not path.is_file():
                raise DataError(path, f"listed in {MANIFEST_NAME} but missing")
            digest = file_sha256(path)
            if digest != item["sha256"]:
                raise DataError(path, f"checksum mismatch (sha256 {digest[:12]}..., manifest {item['sha256'][:12]}...)")
            summary["bytes"] += path.stat().st_size
            if verify_contents:
                scene = load_scene(path, sizes)
                if int(scene["seed"]) != item["seed"]:
                    raise DataError(path, f"scene seed {int(scene['seed'])}, manifest says {item['seed']}")
                objects += len(scene["boxes"])
                points += len(scene["points"])
        summary["splits"][split] = {"scenes": len(entry["files"]), "objects": objects, "points": points}
    return summary

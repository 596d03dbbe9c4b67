"""Argoverse 2 logs -> minidetra scenes (`minidetra.data.av2`, `convert-av2`), checked on the two real sample logs
shipped in data_tiny/av2/raw against computations that do not share the converter's code: scipy's rotations,
shapely's polygons, the raw feather and JSON files read here, and AV2's own `num_interior_pts`.

The sample: log 7fab2350 has LiDAR at two annotated sweeps (t0 = sweep 116 and 117 of 156), log adcf7d18 at one,
its first annotated sweep -- which has no history, so the converter lists it as skipped (H = 5 is the format's).
"""
from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest
import shapely
import torch
from scipy.spatial.transform import Rotation

from minidetra.cli import main
from minidetra.config import get_config
from minidetra.data.av2 import convert_scene, open_log, quat_to_matrix, relative_pose, transform_points
from minidetra.data.av2_convert import SOURCES_NAME, convert_logs
from minidetra.data.io import DataError, check_data, load_scene
from minidetra.map.lane_graph import LEFT, PREDECESSOR, RIGHT, SUCCESSOR, build_lane_graph

ROOT = Path(__file__).resolve().parents[1]
RAW = ROOT / "data_tiny" / "av2" / "raw"
LOGS = sorted((RAW / "sensor" / "val").iterdir())
LOG_7FAB, LOG_ADCF = LOGS
SHARED = ROOT.parent / "shared" / "av2_sample"
NS = 1e-9


def _table(path: Path) -> dict[str, np.ndarray]:
    t = feather.read_table(path)
    return {c: t[c].to_numpy(zero_copy_only=False) for c in t.column_names}


def _scipy_pose(table: dict, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Row k of a pose/annotation table as (R, t), R from scipy (quaternion in scalar-last order)."""
    q = [table["qx"][k], table["qy"][k], table["qz"][k], table["qw"][k]]
    return Rotation.from_quat(q).as_matrix(), np.array([table["tx_m"][k], table["ty_m"][k], table["tz_m"][k]])


@pytest.fixture(scope="module")
def converted(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("av2") / "data"
    return out, convert_logs(LOGS, out)


def _scenes(converted) -> list[tuple[dict, dict]]:
    out, sources = converted
    return [(load_scene(out / "val" / r["name"]), r) for r in sources["scenes"]["val"]]


# ------------------------------------------------------------------------------------------------------------
def test_shipped_sample_is_an_unchanged_copy():
    """data_tiny/av2/raw is the shared sample, byte for byte (README and licence note included)."""
    if not SHARED.is_dir():
        pytest.skip("../shared/av2_sample is not beside this clone")
    files = sorted(p.relative_to(SHARED) for p in SHARED.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(RAW) for p in RAW.rglob("*") if p.is_file())
    assert all((SHARED / f).read_bytes() == (RAW / f).read_bytes() for f in files)


def test_the_sample_converts_with_its_gaps_listed(converted):
    """Two scenes from log 7fab2350; log adcf7d18's only sweep is skipped with its reason; the sources say how
    many sweeps really have points and which ego waypoints lie beyond the pose log."""
    _, sources = converted
    records = sources["scenes"]["val"]
    assert [(r["log_id"][:8], r["sweeps_with_points"]) for r in records] == [("7fab2350", [0.0]),
                                                                            ("7fab2350", [-0.100196, 0.0])]
    assert [(s["log_id"][:8], s["reason"]) for s in sources["skipped"]] == [
        ("adcf7d18", "t0 is the first annotated sweep of the log: H = 5 sweeps of history need 4 before it")]
    assert all(r["ego_future_extrapolated_s"] == [4.5, 5.0] for r in records)   # the pose log ends 4.3 / 4.2 s on
    for scene, record in _scenes(converted):
        np.testing.assert_allclose(np.unique(scene["points"][:, 3]), record["sweeps_with_points"], atol=1e-6)
        assert len(scene["boxes"]) == record["objects"] == 16


def test_boxes_agree_with_av2_num_interior_pts(converted):
    """Points of the t0 sweep inside each converted box (shapely polygon of (x, y, l, w, theta), bounds included,
    and the cuboid's z extent from the raw annotation) == AV2's num_interior_pts, for all 48 targets of the three
    sample sweeps (adcf7d18's sweep is converted in memory with H = 1).

    Tolerance: a point may flip only if it lies within float32 rounding (~1e-6 m at 40 m) of a box face; the bound
    allowed per box is the number of points within 1e-4 m of its faces. In the sample it is 0 and all 48 agree
    exactly (the float16 coordinates of AV2's files are exact in float32)."""
    log = open_log(LOG_ADCF)
    t0 = int(log.lidar_ns[0])
    cases = [(scene, record, LOG_7FAB) for scene, record in _scenes(converted)]
    cases.append((*convert_scene(log, t0, np.array([t0]), seed=0), LOG_ADCF))
    exact = 0
    for scene, record, log_dir in cases:
        ann = _table(log_dir / "annotations.feather")
        pts = scene["points"][scene["points"][:, 3] == 0].astype(np.float64)
        for n, uuid in enumerate(record["track_uuids"]):
            row = int(np.flatnonzero((ann["timestamp_ns"] == record["t0_ns"]) & (ann["track_uuid"] == uuid))[0])
            x, y, l, w, th = scene["boxes"][n].astype(np.float64)
            c, s = np.cos(th), np.sin(th)
            corners = [(x + c * a * l / 2 - s * b * w / 2, y + s * a * l / 2 + c * b * w / 2)
                       for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
            polygon = shapely.Polygon(corners)
            dz = np.abs(pts[:, 2] - ann["tz_m"][row]) - scene["heights"][n] / 2
            inside = shapely.intersects_xy(polygon, pts[:, 0], pts[:, 1]) & (dz <= 0)
            near = (shapely.distance(polygon.exterior, shapely.points(pts[:, :2])) < 1e-4) | (np.abs(dz) < 1e-4)
            assert abs(int(inside.sum()) - int(ann["num_interior_pts"][row])) <= int(near.sum()), (uuid, n)
            exact += int(inside.sum()) == int(ann["num_interior_pts"][row])
    assert exact == 48 == sum(len(c[1]["track_uuids"]) for c in cases)


def test_city_ego_city_round_trip_is_the_identity():
    """The converter's quaternions equal scipy's; city -> ego(t0) -> city is the identity on the map's boundary
    points; a target's history pose at t0 - 0.4 s, taken back to the city, is where AV2 annotated it then."""
    poses = _table(LOG_7FAB / "city_SE3_egovehicle.feather")
    quats = np.stack([poses[k] for k in ("qw", "qx", "qy", "qz")], axis=1)
    theirs = Rotation.from_quat(quats[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(quat_to_matrix(quats), theirs, atol=1e-12)
    log = open_log(LOG_7FAB)
    t0 = int(log.lidar_ns[-1])
    rot0, trans0 = _scipy_pose(poses, int(np.flatnonzero(poses["timestamp_ns"] == t0)[0]))
    city_map = json.loads(next((LOG_7FAB / "map").glob("log_map_archive_*.json")).read_text())
    city = np.array([[p["x"], p["y"], p["z"]] for seg in city_map["lane_segments"].values()
                     for p in seg["left_lane_boundary"]])
    ego = transform_points(*relative_pose(rot0, trans0, np.eye(3), np.zeros(3)), city)    # T0^-1 p
    np.testing.assert_allclose(transform_points(rot0, trans0, ego), city, atol=1e-9)
    assert np.abs(city[:, :2]).min() > 1000 and np.abs(ego[:, :2]).min() < 10             # a real change of frame

    slots = [int(s) for s in log.annotated_ns[log.annotated_ns <= t0][-5:]]
    scene, record = convert_scene(log, t0, np.array(slots), seed=0)
    ann = _table(LOG_7FAB / "annotations.feather")
    rot_s, trans_s = _scipy_pose(poses, int(np.flatnonzero(poses["timestamp_ns"] == slots[0])[0]))
    for n, uuid in enumerate(record["track_uuids"]):
        row = int(np.flatnonzero((ann["timestamp_ns"] == slots[0]) & (ann["track_uuid"] == uuid))[0])
        in_city = rot_s @ np.array([ann["tx_m"][row], ann["ty_m"][row], ann["tz_m"][row]]) + trans_s
        np.testing.assert_allclose(scene["history"][n, 0, :2], (rot0.T @ (in_city - trans0))[:2], atol=1e-4)


def test_static_objects_stay_where_they_are(converted):
    """Objects that do not move in the city (their annotated city positions over the next 5 s within 0.3 m,
    computed here with scipy: 18 of the 32 targets) stay as close to their t0 box in the converted futures, while
    the ego drives more than 9 m over the same time: the futures are in the t0 frame, not in each sweep's own."""
    poses, ann = _table(LOG_7FAB / "city_SE3_egovehicle.feather"), _table(LOG_7FAB / "annotations.feather")
    checked = 0
    for scene, record in _scenes(converted):
        assert np.linalg.norm(scene["ego_future"][6, :2]) > 9.0                           # 3.5 s on
        for n, uuid in enumerate(record["track_uuids"]):
            rows = np.flatnonzero(ann["track_uuid"] == uuid)
            rows = rows[(ann["timestamp_ns"][rows] >= record["t0_ns"])
                        & (ann["timestamp_ns"][rows] <= record["t0_ns"] + 5e9)]
            city = []
            for r in rows:
                rot, trans = _scipy_pose(poses, int(np.flatnonzero(poses["timestamp_ns"] == ann["timestamp_ns"][r])[0]))
                city.append(rot @ np.array([ann["tx_m"][r], ann["ty_m"][r], ann["tz_m"][r]]) + trans)
            city = np.array(city)                                                     # from t0 on, 10 Hz
            city_move = np.linalg.norm(city[:, :2] - city[0, :2], axis=1).max()
            if city_move > 0.3:
                continue
            valid = scene["future_valid"][n]
            drift = np.linalg.norm(scene["futures"][n, valid, :2] - scene["boxes"][n, :2], axis=1)
            # a rigid change of frame keeps distances (up to the ground-plane projection of a <= 3 deg tilt)
            assert valid.any() and drift.max() <= city_move + 0.02 and not scene["dynamic"][n], (uuid, drift)
            checked += 1
    assert checked == 18                                                                  # parked cars abound


def test_ego_future_matches_integrated_pose_differences(converted):
    """ego_future (x, y, theta in the t0 frame) == the product of the pose log's step-by-step increments
    T_{k-1}^-1 T_k from t0 on (scipy), at every waypoint inside the pose log; ego_past likewise backwards."""
    poses = _table(LOG_7FAB / "city_SE3_egovehicle.feather")
    ts = poses["timestamp_ns"]
    annotated = np.unique(_table(LOG_7FAB / "annotations.feather")["timestamp_ns"])
    for scene, record in _scenes(converted):
        k0 = int(np.flatnonzero(ts == record["t0_ns"])[0])

        def integrate(direction: int, stop: int) -> dict[int, np.ndarray]:
            rot, trans, out = np.eye(3), np.zeros(3), {}
            for k in range(k0 + direction, stop, direction):
                r_prev, t_prev = _scipy_pose(poses, k - direction)
                r_k, t_k = _scipy_pose(poses, k)
                step_r, step_t = r_prev.T @ r_k, r_prev.T @ (t_k - t_prev)               # T_prev^-1 T_k
                rot, trans = rot @ step_r, rot @ step_t + trans
                out[int(ts[k])] = np.array([trans[0], trans[1], np.arctan2(rot[1, 0], rot[0, 0])])
            return out

        forward, backward = integrate(1, len(ts)), integrate(-1, -1)
        times = np.array(sorted(forward))
        values = np.stack([forward[t] for t in times])
        values[:, 2] = np.unwrap(values[:, 2])
        known = 0
        for w in range(10):
            if (w + 1) * 0.5 in record["ego_future_extrapolated_s"]:
                continue
            want = record["t0_ns"] + (w + 1) * 500_000_000
            near = annotated[np.argmin(np.abs(annotated - want))]     # the annotated sweep, else the time itself
            at = near if abs(near - want) <= 50_000_000 else want
            expected = [np.interp(at, times, values[:, c]) for c in range(3)]
            np.testing.assert_allclose(scene["ego_future"][w], expected, atol=2e-4)
            known += 1
        for h, slot in enumerate(record["sweep_ns"][:-1]):
            np.testing.assert_allclose(scene["ego_past"][h], backward[slot], atol=2e-4)
        assert known == 8 and np.linalg.norm(scene["ego_future"][7, :2]) > 10.0


def test_lane_edges_are_transposes_and_neighbours_mutual(converted):
    """In the converted lanes and their lane graph: predecessor edges are the successor edges reversed, right
    edges the left ones reversed, lane_left/lane_right mutual; every successor pair and neighbour is one AV2 lists,
    and every AV2 link between two kept lanes whose joint lies inside the map is kept."""
    av2_map = json.loads(next((LOG_7FAB / "map").glob("log_map_archive_*.json")).read_text())["lane_segments"]
    cfg = get_config("av2").model.map
    for scene, record in _scenes(converted):
        ids, n = record["lane_ids"], len(record["lane_ids"])
        left, right = scene["lane_left"], scene["lane_right"]
        for i in range(n):
            assert left[i] < 0 or right[left[i]] == i
            assert right[i] < 0 or left[right[i]] == i
            if left[i] >= 0:                  # AV2 says so from one side or the other
                assert (av2_map[str(ids[i])]["left_neighbor_id"] == ids[left[i]]
                        or av2_map[str(ids[left[i]])]["right_neighbor_id"] == ids[i])
        links = {(ids.index(a), ids.index(b)) for a in ids for b in av2_map[str(a)]["successors"] if b in ids}
        links |= {(ids.index(b), ids.index(a)) for a in ids for b in av2_map[str(a)]["predecessors"] if b in ids}
        pairs = {tuple(p) for p in scene["lane_successors"].tolist()}
        pts, off = scene["lane_points"], scene["lane_offsets"]
        joined = {(i, j) for i, j in links if np.abs(pts[off[i + 1] - 1]).max() < 59.9
                  and np.linalg.norm(pts[off[i + 1] - 1] - pts[off[j]]) < 0.5}
        assert joined <= pairs <= links and len(pairs) > 50
        graph = build_lane_graph(scene, cfg)
        edges = {t: {tuple(e) for e in graph["edge_index"][graph["edge_type"] == t].tolist()} for t in range(4)}
        assert edges[PREDECESSOR] == {(r, s) for s, r in edges[SUCCESSOR]}
        assert edges[RIGHT] == {(r, s) for s, r in edges[LEFT]} and len(edges[LEFT]) > 0


def test_converting_twice_gives_identical_bytes(converted, tmp_path):
    """The same logs converted again, this time by 2 worker processes: every file byte-identical."""
    first, _ = converted
    again = tmp_path / "again"
    convert_logs(LOGS, again, workers=2)
    files = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    assert all((first / f).read_bytes() == (again / f).read_bytes() for f in files)


def test_check_data_render_and_evaluate_accept_it(converted, tmp_path, capsys):
    out, _ = converted
    assert check_data(out)["splits"]["val"] == {"scenes": 2, "objects": 32, "points": 286236}
    assert main(["check-data", str(out)]) == 0
    assert main(["render", str(out / "val" / "scene_00001.npz"), "--out", str(tmp_path / "s.png")]) == 0
    assert (tmp_path / "s.png").stat().st_size > 10_000
    assert main(["evaluate", "--checkpoint", str(ROOT / "checkpoints" / "tiny" / "model.pt"), "--data", str(out),
                 "--bootstrap", "0", "--json", str(tmp_path / "eval.json")]) == 0
    results = json.loads((tmp_path / "eval.json").read_text())
    final = results["final"]
    assert 0.0 <= final["ap@0.5"] <= final["ap@0.3"] < 0.2                    # the toy-trained model, far off
    # the toy checkpoint sees +-25.6 m, AV2's targets reach +-40 m: said once on stderr and kept in the JSON
    warning = (f"{ROOT / 'checkpoints' / 'tiny' / 'model.pt'} sees +-25.6 m around the ego but the targets of "
               f"{out} lie within +-40 m: its metrics here are not comparable to those on its own kind of data")
    assert [line for line in capsys.readouterr().err.splitlines() if "warning" in line] == [f"warning: {warning}"]
    assert results["warnings"] == [warning]
    assert final["mr@6"] is None                                             # recall never reaches 80 %


def test_av2_preset_runs_on_a_real_scene_and_a_whole_city_map(converted):
    """The `av2` preset (80 m RoI, 160 x 160 grid) gets a finite loss and gradients from a converted scene after
    the training augmentation (what one training step does; no training is run); the lane graph and map encoder
    handle the whole log map uncropped (163 lanes, over 1000 nodes)."""
    from minidetra.data.augment import SceneAugment
    from minidetra.data.av2_map import lanes_in_frame
    from minidetra.data.dataset import SceneDataset, collate_scenes
    from minidetra.losses import total_loss
    from minidetra.map import MapEncoder
    from minidetra.map.lane_graph import LaneGraphTransform, collate_lane_graphs
    from minidetra.model.detra import DeTra

    cfg = get_config("av2")
    assert cfg.model.lidar.roi_half == 40.0 and cfg.model.lidar.grid_size % 16 == 0
    data = SceneDataset(converted[0], "val")
    scene = SceneAugment.for_world(data.world)(data[1], seed=(0, 1, 0))
    torch.manual_seed(0)
    model = DeTra(cfg.model)
    batch = collate_scenes([LaneGraphTransform(cfg.model.map)(scene)])
    out = model(batch)
    loss, terms = total_loss(out, batch, cfg)
    loss.backward()
    assert out["blocks"][-1]["boxes"].shape == (1, 100, 5) and torch.isfinite(loss)
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    log = open_log(LOG_7FAB)
    lanes, ids = lanes_in_frame(log.lanes, *log.pose(int(log.lidar_ns[-1])), 1e4)
    graph = build_lane_graph(lanes, dataclasses.replace(cfg.model.map, node_radius=1e4))
    assert len(ids) == 163 and len(graph["node_pose"]) > 1000
    with torch.no_grad():
        tokens = MapEncoder(cfg.model.map)(collate_lane_graphs([graph]))["tokens"]
    assert torch.isfinite(tokens).all()


# ------------------------------------------------------------------------------------------------------------
# Bad input: one line naming the file, or a listed skip
# ------------------------------------------------------------------------------------------------------------
def _copy_log(tmp_path: Path) -> Path:
    dst = tmp_path / "sensor" / "val" / LOG_7FAB.name
    shutil.copytree(LOG_7FAB, dst)
    return dst


def _write(path: Path, table: dict) -> None:
    feather.write_feather(pa.table(table), path)


@pytest.mark.parametrize("damage, file, problem", [
    (lambda d: (d / "annotations.feather").unlink(), "annotations.feather", "file not found"),
    (lambda d: shutil.rmtree(d / "map"), "map", "a log without a map cannot be converted"),
    (lambda d: _write(d / "annotations.feather", {**(t := _table(d / "annotations.feather")),
                                                  "category": np.full(len(t["category"]), "HOVERCRAFT")}),
     "annotations.feather", "unknown category 'HOVERCRAFT'"),
    (lambda d: (d / "city_SE3_egovehicle.feather").write_bytes(b"not a feather file"),
     "city_SE3_egovehicle.feather", "not a readable feather file"),
])
def test_bad_logs_are_one_line_naming_the_file(tmp_path, capsys, damage, file, problem):
    log = _copy_log(tmp_path)
    damage(log)
    with pytest.raises(DataError, match=problem) as err:
        convert_logs([log], tmp_path / "out")
    assert err.value.path == str(log / file)
    assert main(["convert-av2", str(log), "--out", str(tmp_path / "out")]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {log / file}: ")
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out.converting-*"))


def test_a_sweep_without_a_pose_is_a_listed_skip(tmp_path, capsys):
    """Remove the ego pose at the oldest history slot of the earlier sweep: that sweep is skipped with the reason,
    the other converts, and the command prints the skip."""
    log = _copy_log(tmp_path)
    poses = _table(log / "city_SE3_egovehicle.feather")
    slot = 315966264859722000                                             # t0 - 0.4 s of the earlier sweep
    _write(log / "city_SE3_egovehicle.feather", {k: v[poses["timestamp_ns"] != slot] for k, v in poses.items()})
    assert main(["convert-av2", str(log), "--out", str(tmp_path / "out")]) == 0
    printed = capsys.readouterr().out
    sources = json.loads((tmp_path / "out" / SOURCES_NAME).read_text())
    assert sources["skipped"] == [{"log_id": log.name, "t0_ns": 315966265259836000,
                                   "reason": f"no ego pose at {slot} in city_SE3_egovehicle.feather"}]
    assert f"skipped {log.name} sweep 315966265259836000: no ego pose at {slot}" in printed
    assert len(sources["scenes"]["val"]) == 1 and check_data(tmp_path / "out")["splits"]["val"]["scenes"] == 1


def test_out_folder_is_replaced_only_when_asked_and_ours(tmp_path):
    log = _copy_log(tmp_path)
    out = tmp_path / "out"
    convert_logs([log], out)
    with pytest.raises(DataError, match="pass --overwrite"):
        convert_logs([log], out)
    convert_logs([log], out, every=2, overwrite=True)
    assert len(json.loads((out / SOURCES_NAME).read_text())["scenes"]["val"]) == 1
    (out / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match="not written by convert-av2"):
        convert_logs([log], out, overwrite=True)
    assert (out / "notes.txt").read_text() == "mine" and check_data(out)


def test_an_roi_mismatch_is_named_only_when_there_is_one():
    """A `paper` checkpoint (+-40 m) on toy data (+-25.6 m) was evaluated without a word; tiny on toy is silent."""
    from minidetra.config import WorldConfig, get_config
    from minidetra.evaluate import roi_mismatch

    assert roi_mismatch(get_config("tiny"), WorldConfig(), "c.pt", "data_tiny") is None
    assert roi_mismatch(get_config("paper"), WorldConfig(), "c.pt", "data_tiny") == (
        "c.pt sees +-40 m around the ego but the targets of data_tiny lie within +-25.6 m: its metrics here are "
        "not comparable to those on its own kind of data")


def test_the_manifest_names_the_converter_not_the_simulator(converted, tmp_path):
    """Converted scenes were filed as made by minidetra's simulator; the generator is now the converter, and a
    manifest naming an unknown generator is refused with one line."""
    from minidetra.data.io import SIMULATOR, read_manifest

    out, _ = converted
    generator = read_manifest(out)["generator"]
    assert generator["converter"] == "minidetra.data.av2_convert" and "simulator" not in generator
    forged = tmp_path / "forged"
    shutil.copytree(out, forged)
    manifest = json.loads((forged / "manifest.json").read_text())
    manifest["generator"] = {"converter": "somebody.else", "world": manifest["generator"]["world"]}
    (forged / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match=r"manifest\.json: unknown generator \{'converter': 'somebody.else'\}"):
        read_manifest(forged)
    manifest["generator"] = {"simulator": SIMULATOR, "converter": "minidetra.data.av2_convert",
                             "world": manifest["generator"]["world"]}
    (forged / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match="unknown generator"):
        read_manifest(forged)


def test_render_draws_the_roi_of_the_scenes_own_data(converted, tmp_path, monkeypatch):
    """`render` drew every scene with the toy world's 25.6 m RoI square; an AV2 scene's is 40 m (its manifest)."""
    import minidetra.viz as viz

    drawn, real = [], viz.plot_scene
    monkeypatch.setattr(viz, "plot_scene", lambda scene, ax, **kw: drawn.append(kw["roi_half"]) or real(scene, ax, **kw))
    out, _ = converted
    assert main(["render", str(out / "val" / "scene_00001.npz"), "--out", str(tmp_path / "a.png")]) == 0
    toy = ROOT / "data_tiny" / "val" / "scene_00000.npz"
    assert main(["render", str(toy), "--out", str(tmp_path / "t.png")]) == 0
    assert drawn == [40.0, 25.6]

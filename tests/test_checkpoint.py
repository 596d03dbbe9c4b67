"""Checkpoints: an exact round trip, one-line errors for corrupt, hostile, malformed, mismatched and
wrong-version files, and a full disk that keeps the previous checkpoint."""
import dataclasses as dc

import pytest
import torch

from full_disk import NO_SPACE, fill_disk, leftovers
from minidetra.checkpoint import (CHECKPOINT_FORMAT, CheckpointError, load_model, read_checkpoint,
                                  restore_training_state, save_checkpoint)
from minidetra.config import tiny, to_dict
from minidetra.errors import MinidetraError
from minidetra.data.dataset import collate_scenes
from minidetra.data.handmade import handmade_scene
from minidetra.map.lane_graph import LaneGraphTransform
from minidetra.model.detra import DeTra
from minidetra.train import build_optimizer, cosine_schedule


def small_config(d=32):
    cfg = tiny()
    m = cfg.model
    model = dc.replace(m, lidar=dc.replace(m.lidar, channels=16, pointnet_hidden=16, deform_heads=2),
                       map=dc.replace(m.map, width=16, num_layers=1), d=d, heads=2, num_queries=8, num_modes=2,
                       num_blocks=1, header_channels=16, header_tower_layers=1, pre_nms_topk=32)
    return dc.replace(cfg, model=model)


@pytest.fixture()
def saved(tmp_path):
    cfg = small_config()
    torch.manual_seed(0)
    model = DeTra(cfg.model)
    opt = build_optimizer(model, cfg.train)
    sched = cosine_schedule(opt, 10)
    for p in model.parameters():                 # give the optimizer some state
        p.grad = torch.ones_like(p)
    opt.step()
    sched.step()
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, model, cfg, 7, opt, sched)
    return path, cfg, model, opt, sched


def one_line(err):
    msg = str(err.value)
    assert "\n" not in msg
    return msg


def test_round_trip(saved):
    path, cfg, model, opt, sched = saved
    loaded, cfg2, data = load_model(path)
    assert cfg2 == cfg and data["step"] == 7 and data["format_version"] == CHECKPOINT_FORMAT
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k == k2 and torch.equal(a, b)
    assert not loaded.training
    batch = collate_scenes([LaneGraphTransform(cfg.model.map)(handmade_scene(3))])
    model.eval()
    with torch.no_grad():
        torch.testing.assert_close(model(batch)["blocks"][-1]["boxes"], loaded(batch)["blocks"][-1]["boxes"])
    # the training state comes back too
    fresh = DeTra(cfg.model)
    opt2 = build_optimizer(fresh, cfg.train)
    sched2 = cosine_schedule(opt2, 10)
    torch.manual_seed(123)                       # the stored RNG state replaces this
    step = restore_training_state(path, read_checkpoint(path), fresh, opt2, sched2)
    assert step == 7 and sched2.last_epoch == sched.last_epoch
    assert opt2.state_dict()["state"][0]["exp_avg"].equal(opt.state_dict()["state"][0]["exp_avg"])
    torch.testing.assert_close(torch.get_rng_state(), torch.load(path, weights_only=True)["rng"]["torch"])


def test_missing_and_corrupt_files(tmp_path, saved):
    with pytest.raises(CheckpointError) as err:
        read_checkpoint(tmp_path / "nope.pt")
    assert "nope.pt" in one_line(err) and "no such" in one_line(err)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"this is not a checkpoint")
    with pytest.raises(CheckpointError) as err:
        load_model(garbage)
    assert "garbage.pt" in one_line(err) and "not a minidetra checkpoint" in one_line(err)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(saved[0].read_bytes()[:5000])
    with pytest.raises(CheckpointError) as err:
        load_model(truncated)
    assert "truncated.pt" in one_line(err)
    plain = tmp_path / "plain.pt"
    torch.save([1, 2, 3], plain)
    with pytest.raises(CheckpointError, match="not a minidetra checkpoint"):
        read_checkpoint(plain)


def test_wrong_format_version(tmp_path, saved):
    data = torch.load(saved[0], weights_only=True)
    data["format_version"] = CHECKPOINT_FORMAT + 1
    path = tmp_path / "future.pt"
    torch.save(data, path)
    with pytest.raises(CheckpointError) as err:
        load_model(path)
    assert "future.pt" in one_line(err) and f"version {CHECKPOINT_FORMAT + 1}" in one_line(err)


def test_config_that_does_not_match_the_weights(tmp_path, saved):
    data = torch.load(saved[0], weights_only=True)
    data["config"] = to_dict(small_config(d=48))           # shapes differ
    wrong_shape = tmp_path / "shape.pt"
    torch.save(data, wrong_shape)
    with pytest.raises(CheckpointError) as err:
        load_model(wrong_shape)
    assert "shape.pt" in one_line(err) and "config does not match the weights" in one_line(err)
    assert "of another shape" in one_line(err)

    data = torch.load(saved[0], weights_only=True)
    cfg = small_config()
    data["config"] = to_dict(dc.replace(cfg, model=dc.replace(cfg.model, num_blocks=2)))   # keys missing
    missing = tmp_path / "keys.pt"
    torch.save(data, missing)
    with pytest.raises(CheckpointError) as err:
        load_model(missing)
    assert "missing" in one_line(err) and "blocks.1." in one_line(err)

    data = torch.load(saved[0], weights_only=True)
    data["config"]["model"]["no_such_field"] = 1
    unknown = tmp_path / "unknown.pt"
    torch.save(data, unknown)
    with pytest.raises(CheckpointError) as err:
        load_model(unknown)
    assert "unknown.pt" in one_line(err) and "no_such_field" in one_line(err)


def test_checkpoint_error_is_a_minidetra_error():
    """Caught once, by the command line's `main` (and still a RuntimeError, as before)."""
    assert issubclass(CheckpointError, MinidetraError) and issubclass(CheckpointError, RuntimeError)


class _RunsCode:
    """A pickled object whose loading would run code (here: create a file)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_hostile_files_are_not_minidetra_checkpoints(tmp_path):
    """Random bytes and files holding Python objects are "not a minidetra checkpoint" -- without torch's advice to
    load them with weights_only=False (which would run the file's code), and without running anything."""
    marker = tmp_path / "code_ran"
    files = {"objects.pt": {"model": _RunsCode(marker)}, "module.pt": torch.nn.Linear(2, 2)}
    for name, obj in files.items():
        torch.save(obj, tmp_path / name)
    (tmp_path / "random.pt").write_bytes(bytes(range(256)) * 4)
    for name in (*files, "random.pt"):
        with pytest.raises(CheckpointError) as err:
            load_model(tmp_path / name)
        msg = one_line(err)
        assert msg.startswith(f"{tmp_path / name}: not a minidetra checkpoint"), msg
        assert "weights_only" not in msg and "KeyError" not in msg, msg
    assert not marker.exists()


def _edited(tmp_path, saved, name, edit):
    data = torch.load(saved[0], weights_only=True)
    edit(data)
    path = tmp_path / name
    torch.save(data, path)
    return path


@pytest.mark.parametrize("name, edit, words", [
    ("int_model.pt", lambda d: d.update(model=3), ("'model' is 3, not a dict of named tensors",)),
    ("nan.pt", lambda d: next(v for v in d["model"].values() if v.is_floating_point()).fill_(float("nan")),
     ("NaN", "weights")),
    ("negative_step.pt", lambda d: d.update(step=-5), ("'step' is -5",)),
    ("rng_string.pt", lambda d: d.update(rng="abc"), ("'rng' is 'abc'",)),
    ("rng_entry.pt", lambda d: d.update(rng={"torch": "abc"}), ("'rng'",)),
])
def test_malformed_entries_are_one_line(tmp_path, saved, name, edit, words):
    """Each used to load: a traceback later (an int as the weights), a silent skip (an rng string), NaN outputs, or
    a resume from step -5."""
    path = _edited(tmp_path, saved, name, edit)
    with pytest.raises(CheckpointError) as err:
        data = read_checkpoint(path)
        load_model(path)
        model, cfg = saved[2], saved[1]
        opt = build_optimizer(model, cfg.train)
        restore_training_state(path, data, model, opt, cosine_schedule(opt, 10))
    msg = one_line(err)
    assert msg.startswith(f"{path}: ") and all(w in msg for w in words), msg


def _partial_write_then_runtime_error(obj, f, *args, **kwargs):
    """torch.save on a full disk: some bytes reach the file, then its C++ writer raises a RuntimeError."""
    if isinstance(f, (str, bytes)) or hasattr(f, "__fspath__"):
        with open(f, "wb") as out:
            out.write(b"PK\x03\x04 partial")
    else:
        f.write(b"PK\x03\x04 partial")
    raise RuntimeError("[enforce fail at inline_container.cc:595] . PytorchStreamWriter failed writing file "
                       "data/3: file write failed")


def test_a_failed_save_keeps_the_previous_checkpoint(saved, monkeypatch):
    """The RuntimeError torch raises on a full disk used to escape as a traceback, leaving a partial .tmp."""
    path, cfg, model, opt, sched = saved
    before = path.read_bytes()
    monkeypatch.setattr(torch, "save", _partial_write_then_runtime_error)
    with pytest.raises(MinidetraError) as err:
        save_checkpoint(path, model, cfg, 8, opt, sched)
    msg = one_line(err)
    assert msg.startswith(f"{path}: cannot write it") and "file write failed" in msg and "enforce" not in msg
    assert "previous file is kept" in msg
    assert path.read_bytes() == before and leftovers(path.parent) == []


def test_a_full_disk_names_the_reason(saved, monkeypatch):
    """With the real torch.save: the system's reason ("No space left on device") reaches the message."""
    path, cfg, model, opt, sched = saved
    before = path.read_bytes()
    fill_disk(monkeypatch, limit=20_000)
    with pytest.raises(MinidetraError) as err:
        save_checkpoint(path, model, cfg, 8, opt, sched)
    assert one_line(err) == f"{path}: cannot write it ({NO_SPACE}); the previous file is kept"
    with pytest.raises(MinidetraError) as err:
        save_checkpoint(path.with_name("new.pt"), model, cfg, 8)      # export_weights' call
    assert "no partial file is left" in one_line(err)
    assert path.read_bytes() == before and leftovers(path.parent) == []
    assert not path.with_name("new.pt").exists()

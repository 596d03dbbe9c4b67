"""Training and evaluation commands: overfitting a few scenes, exact resume, the non-finite stop, the CLI."""
import dataclasses as dc
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import minidetra.train as train_mod
from minidetra.checkpoint import read_checkpoint
from minidetra.cli import main
from minidetra.config import tiny
from minidetra.errors import UsageError
from minidetra.metrics.evaluate import RESULT_KEYS
from minidetra.train import LAST_NAME, LOG_NAME, TrainingError, batch_indices, train

DATA = Path(__file__).resolve().parents[1] / "data_tiny"


def small_config(steps, **train_changes):
    """tiny, narrowed so that a training step takes ~0.2 s on one core."""
    cfg = tiny()
    m = cfg.model
    model = dc.replace(m, lidar=dc.replace(m.lidar, channels=16, pointnet_hidden=16, deform_heads=2),
                       map=dc.replace(m.map, width=16, num_layers=1), d=32, heads=2, num_queries=16, num_modes=3,
                       num_blocks=2, header_channels=16, header_tower_layers=1, pre_nms_topk=64)
    tc = dc.replace(cfg.train, **{"steps": steps, "batch_size": 2, "log_every": 1, "ckpt_every": 1000, "lr": 2e-3,
                                  **train_changes})
    return dc.replace(cfg, model=model, train=tc)


def test_batch_indices_are_epochs_of_permutations():
    seen = [i for s in range(6) for i in batch_indices(s, 4, 2, seed=3)]      # 3 epochs of 4 scenes
    for e in range(3):
        assert sorted(seen[4 * e:4 * e + 4]) == [0, 1, 2, 3]
    assert seen == [i for s in range(6) for i in batch_indices(s, 4, 2, seed=3)]
    assert seen != [i for s in range(6) for i in batch_indices(s, 4, 2, seed=4)]


def test_overfits_two_scenes(tmp_path):
    cfg = small_config(steps=40, augment_rotate=False)                    # two fixed scenes, learnt by heart
    records = train(cfg, tmp_path / "run", DATA, num_scenes=2, progress=False)
    total = [r["total"] for r in records]
    assert len(total) == 40
    first, last = sum(total[:3]) / 3, sum(total[-3:]) / 3
    assert last < 0.4 * first, (first, last)
    assert records[-1]["block2/num_tp"] > 0                  # the blocks learn to localise (IoU > 0.5)
    log = [json.loads(line) for line in (tmp_path / "run" / LOG_NAME).read_text().splitlines()]
    assert log == records and {"init/cls", "block1/det_giou", "block2/for_nll", "lr"} <= set(log[0])
    assert (tmp_path / "run" / LAST_NAME).is_file() and read_checkpoint(tmp_path / "run" / LAST_NAME)["step"] == 40


def test_augmented_batches_are_a_pure_function_of_seed_and_step():
    from minidetra.data.augment import SceneAugment
    from minidetra.data.dataset import SceneDataset
    from minidetra.map.lane_graph import LaneGraphTransform
    from minidetra.train import SceneCache

    cfg = tiny()
    assert cfg.train.augment_rotate and not cfg.train.augment_reflect
    ds = SceneDataset(DATA, "train")

    def cache(seed):
        return SceneCache(ds, LaneGraphTransform(cfg.model.map), augment=SceneAugment.for_world(ds.world, reflect=False),
                          seed=seed)

    a, b = cache(0), cache(0)
    first, again = a.batch([0, 1], step=7), b.batch([0, 1], step=7)
    for key in ("points", "boxes", "futures", "lane_points"):
        assert torch.equal(first[key], again[key])
    other = a.batch([0, 1], step=8)
    assert not torch.equal(first["boxes"], other["boxes"])                  # a new angle every step
    assert not torch.equal(first["boxes"], cache(1).batch([0, 1], step=7)["boxes"])
    plain = SceneCache(ds, LaneGraphTransform(cfg.model.map)).batch([0, 1])  # no augmentation: the scenes as stored
    assert torch.equal(plain["boxes"][0, :len(ds[0]["boxes"])], torch.as_tensor(ds[0]["boxes"]))
    # a rotation about the ego keeps each kept box's size and its distance from the ego
    for s in range(2):
        raw = plain["boxes"][s][plain["boxes_valid"][s]]                        # (N, 5)
        rot = first["boxes"][s][first["boxes_valid"][s]]                        # (N' <= N, 5)
        assert 0 < len(rot) <= len(raw)
        key = lambda b: torch.stack([b[:, 2], b[:, 3], b[:, :2].norm(dim=-1)], 1)   # (l, w, range)
        gap = (key(rot)[:, None] - key(raw)[None]).abs().amax(-1).amin(1)       # (N',) nearest raw box
        assert float(gap.max()) < 1e-4


def test_resume_equals_uninterrupted(tmp_path):
    cfg = small_config(steps=6, ckpt_every=2)                              # with tiny's rotation augmentation
    cfg = dc.replace(cfg, model=dc.replace(cfg.model, dropout=0.1))          # resume must also restore the RNG
    whole = train(cfg, tmp_path / "a", DATA, num_scenes=3, progress=False)
    part1 = train(cfg, tmp_path / "b", DATA, num_scenes=3, stop_after=3, progress=False)
    assert read_checkpoint(tmp_path / "b" / LAST_NAME)["step"] == 3
    part2 = train(cfg, tmp_path / "b", DATA, num_scenes=3, resume=True, progress=False)
    drop = ("elapsed_s",)
    strip = [{k: v for k, v in r.items() if k not in drop} for r in part1 + part2]
    assert strip == [{k: v for k, v in r.items() if k not in drop} for r in whole]   # same seed, same losses
    a = read_checkpoint(tmp_path / "a" / LAST_NAME)["model"]
    b = read_checkpoint(tmp_path / "b" / LAST_NAME)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "a" / "ckpt_000004.pt").is_file()
    with pytest.raises(TrainingError, match="already holds a run"):
        train(cfg, tmp_path / "a", DATA, num_scenes=3, progress=False)
    with pytest.raises(TrainingError, match="another config"):
        train(dc.replace(cfg, train=dc.replace(cfg.train, seed=5)), tmp_path / "b", DATA, resume=True, progress=False)


def test_non_finite_loss_stops_with_a_clear_message(tmp_path, monkeypatch):
    real = train_mod.total_loss
    calls = {"n": 0}

    def poisoned(outputs, batch, cfg):
        loss, terms = real(outputs, batch, cfg)
        calls["n"] += 1
        if calls["n"] == 3:                                   # step 3: one forecasting term becomes nan
            terms = {**terms, "block2/for_nll": torch.tensor(float("nan")), "total": torch.tensor(float("nan"))}
            loss = loss * float("nan")
        return loss, terms

    monkeypatch.setattr(train_mod, "total_loss", poisoned)
    with pytest.raises(TrainingError) as err:
        train(small_config(steps=10), tmp_path / "run", DATA, num_scenes=2, progress=False)
    msg = str(err.value)
    assert "step 3" in msg and "'block2/for_nll'" in msg and "nan" in msg and "\n" not in msg
    assert len((tmp_path / "run" / LOG_NAME).read_text().splitlines()) == 2    # nothing logged after step 2


def test_train_and_evaluate_commands(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(train_mod, "get_config", lambda name: small_config(steps=2))   # a fast "tiny"
    run = tmp_path / "run"
    assert main(["train", "--config", "tiny", "--out", str(run), "--data", str(DATA), "--steps", "2",
                 "--batch-size", "1"]) == 0
    assert main(["train", "--config", "tiny", "--out", str(run), "--data", str(DATA)]) == 1
    assert "already holds a run" in capsys.readouterr().err
    out_json = tmp_path / "metrics.json"
    assert main(["evaluate", "--checkpoint", str(run / LAST_NAME), "--data", str(DATA), "--split", "val",
                 "--json", str(out_json)]) == 0
    printed = capsys.readouterr().out
    assert "i=0" in printed and "i=2" in printed and "AP@0.5" in printed
    results = json.loads(out_json.read_text())
    assert [r["block"] for r in results["blocks"]] == [0, 1, 2]
    # SPEC §8 keys, plus the 95 % intervals the CLI adds by default (one per metric)
    assert set(results["final"]) == set(RESULT_KEYS) | {"ci"} and results["final"] == results["blocks"][-1]
    assert set(results["final"]["ci"]) == set(RESULT_KEYS) - {"block"}
    for row in results["blocks"]:
        assert all(row[k] is None or 0.0 <= row[k] <= 1.0 for k in ("ap@0.3", "ap@0.5", "ap@0.7"))
    assert main(["evaluate", "--checkpoint", str(tmp_path / "missing.pt")]) == 1
    assert "missing.pt: no such checkpoint file" in capsys.readouterr().err


def test_training_repeats_bit_for_bit_at_two_threads(tmp_path):
    """Same seed, same losses and weights at 2 threads on the tiny preset's real sizes (a multi-threaded indexed
    add in the gradient of the LiDAR fusion's level embedding used to make the float sums differ)."""
    cfg = tiny()
    cfg = dc.replace(cfg, train=dc.replace(cfg.train, steps=3, batch_size=2, log_every=1, ckpt_every=1000))
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        runs = [train(cfg, tmp_path / name, DATA, num_scenes=4, progress=False) for name in ("a", "b")]
    finally:
        torch.set_num_threads(threads)
    strip = [[{k: v for k, v in r.items() if k != "elapsed_s"} for r in run] for run in runs]
    assert strip[0] == strip[1]
    a, b = (read_checkpoint(tmp_path / name / LAST_NAME)["model"] for name in ("a", "b"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_sigint_mid_step_stops_between_steps_and_resume_is_exact(tmp_path, monkeypatch):
    """Ctrl-C in the middle of step 4: the step finishes, last.pt holds exactly 4 steps, train raises
    TrainingInterrupted, and --resume then reproduces the uninterrupted run's losses and weights."""
    import os
    import signal

    import minidetra.train as train_module
    from minidetra.train import TrainingInterrupted

    cfg = small_config(steps=6, ckpt_every=1000)
    cfg = dc.replace(cfg, model=dc.replace(cfg.model, dropout=0.1))
    whole = train(cfg, tmp_path / "a", DATA, num_scenes=3, progress=False)
    calls = {"n": 0}
    real_loss = train_module.total_loss

    def loss_with_ctrl_c(outputs, batch, c):
        calls["n"] += 1
        if calls["n"] == 4:                                   # the signal lands inside step 4
            os.kill(os.getpid(), signal.SIGINT)
        return real_loss(outputs, batch, c)

    monkeypatch.setattr(train_module, "total_loss", loss_with_ctrl_c)
    with pytest.raises(TrainingInterrupted, match="interrupted at step 4 of 6.*--resume"):
        train(cfg, tmp_path / "b", DATA, num_scenes=3, progress=False)
    monkeypatch.setattr(train_module, "total_loss", real_loss)
    assert read_checkpoint(tmp_path / "b" / LAST_NAME)["step"] == 4
    assert not (tmp_path / "b" / ".lock").exists()
    rest = train(cfg, tmp_path / "b", DATA, num_scenes=3, resume=True, progress=False)
    log = [json.loads(line) for line in (tmp_path / "b" / LOG_NAME).read_text().splitlines()]
    drop = lambda rows: [{k: v for k, v in r.items() if k != "elapsed_s"} for r in rows]   # noqa: E731
    assert drop(log) == drop(whole) and [r["step"] for r in rest] == [5, 6]
    a = read_checkpoint(tmp_path / "a" / LAST_NAME)["model"]
    b = read_checkpoint(tmp_path / "b" / LAST_NAME)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_stop_request_before_the_first_step_still_leaves_a_run_to_resume(tmp_path, monkeypatch):
    """SIGTERM after the run folder is set up (its config and empty log written) but before step 1 -- what
    `ablate --jobs 2` sends its trainings on Ctrl-C, which can land there (a CI run did): training stops at step 0,
    last.pt holds step 0 (before the fix none was written, although the ablation said every running job had saved
    its last step, and --resume refused the folder), and --resume then reproduces the uninterrupted run."""
    import os
    import signal

    import minidetra.train as train_module
    from minidetra.train import TrainingInterrupted

    cfg = small_config(steps=3, ckpt_every=1000)
    cfg = dc.replace(cfg, model=dc.replace(cfg.model, dropout=0.1))
    whole = train(cfg, tmp_path / "a", DATA, num_scenes=3, progress=False)
    real_batches = train_module._batches

    def batches_then_sigterm(*args):
        os.kill(os.getpid(), signal.SIGTERM)                 # lands before the loop's first stop check
        return real_batches(*args)

    monkeypatch.setattr(train_module, "_batches", batches_then_sigterm)
    with pytest.raises(TrainingInterrupted, match="interrupted at step 0 of 3 \\(SIGTERM\\).*--resume"):
        train(cfg, tmp_path / "b", DATA, num_scenes=3, progress=False)
    monkeypatch.setattr(train_module, "_batches", real_batches)
    assert read_checkpoint(tmp_path / "b" / LAST_NAME)["step"] == 0
    rest = train(cfg, tmp_path / "b", DATA, num_scenes=3, resume=True, progress=False)
    drop = lambda rows: [{k: v for k, v in r.items() if k != "elapsed_s"} for r in rows]   # noqa: E731
    assert drop(rest) == drop(whole)
    a = read_checkpoint(tmp_path / "a" / LAST_NAME)["model"]
    b = read_checkpoint(tmp_path / "b" / LAST_NAME)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_second_training_into_a_busy_run_folder_is_refused(tmp_path):
    import subprocess
    import sys

    cfg = small_config(steps=2)
    run = tmp_path / "run"
    run.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (run / ".lock").write_text(str(holder.pid))          # a live training holds the folder
        with pytest.raises(TrainingError, match=f"another training \\(process {holder.pid}\\)"):
            train(cfg, run, DATA, num_scenes=2, progress=False)
        assert not (run / "config.json").exists() and not (run / LOG_NAME).exists()
    finally:
        holder.kill()
        holder.wait()
    train(cfg, run, DATA, num_scenes=2, progress=False)      # its process is gone: the stale lock is taken over
    assert read_checkpoint(run / LAST_NAME)["step"] == 2 and not (run / ".lock").exists()


# ------------------------------------------------------------------------------------------------------------
# one-line errors through the command line (issue 11, defects 8 and 9; issue 12, item 4)
# ------------------------------------------------------------------------------------------------------------
def _error_lines(stderr):
    """stderr without the progress bar; a traceback fails the test."""
    assert "Traceback" not in stderr, stderr
    return [line for line in stderr.splitlines() if line.startswith("error:")]


def test_an_interruption_goes_through_the_cli_as_exit_130(tmp_path, capsys, monkeypatch):
    """`TrainingInterrupted` is an `Interrupted` (and a `TrainingError`): `cli.main` alone prints it and exits 130."""
    from minidetra.errors import Interrupted
    from minidetra.train import TrainingInterrupted

    assert issubclass(TrainingInterrupted, Interrupted) and issubclass(TrainingInterrupted, TrainingError)
    message = f"interrupted at step 4 of 6 (SIGINT); {tmp_path / LAST_NAME} holds it: resume with --resume"

    def interrupted(*args, **kwargs):
        raise TrainingInterrupted(message)

    monkeypatch.setattr(train_mod, "get_config", lambda name: small_config(steps=2))
    monkeypatch.setattr(train_mod, "train", interrupted)
    assert main(["train", "--config", "tiny", "--out", str(tmp_path), "--data", str(DATA)]) == 130
    assert capsys.readouterr().err == message + "\n"


def test_a_second_ctrl_c_stops_at_once_with_one_line_and_keeps_the_last_checkpoint(tmp_path, capsys, monkeypatch):
    """Two Ctrl-C inside step 3 of 6 (checkpoints every 2 steps): the second stops at once -- one line and exit
    130 through `cli.main`, no traceback -- and last.pt still holds step 2, whole; the lock is gone."""
    import os
    import signal

    import minidetra.train as train_module

    calls, real_loss = {"n": 0}, train_module.total_loss

    def loss_with_two_ctrl_c(outputs, batch, c):
        calls["n"] += 1
        if calls["n"] == 3:
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)
        return real_loss(outputs, batch, c)

    monkeypatch.setattr(train_mod, "get_config", lambda name: small_config(steps=6, ckpt_every=2))
    monkeypatch.setattr(train_module, "total_loss", loss_with_two_ctrl_c)
    assert main(["train", "--config", "tiny", "--out", str(tmp_path), "--data", str(DATA)]) == 130
    assert capsys.readouterr().err.splitlines()[-1] == ("stopped at once (Ctrl-C) during train; files are written "
                                                        "atomically, so each one is either as it was or complete")
    assert read_checkpoint(tmp_path / LAST_NAME)["step"] == 2
    assert not (tmp_path / ".lock").exists()


def test_a_seed_that_would_overflow_is_refused(tmp_path, capsys, monkeypatch):
    """`batch_indices` seeds torch with seed * 1_000_003 + epoch; --seed 18446744073709 overflowed it at step 1."""
    monkeypatch.setattr(train_mod, "get_config", lambda name: small_config(steps=2))
    assert main(["train", "--config", "tiny", "--out", str(tmp_path / "run"), "--data", str(DATA), "--steps", "2",
                 "--seed", "18446744073709"]) == 1
    assert _error_lines(capsys.readouterr().err) == [f"error: --seed must be <= {2 ** 32 - 1} (2**32 - 1)"]
    assert not (tmp_path / "run").exists()


def _torch_save_fails_from_call(n):
    """torch.save that works n - 1 times, then fails as on a full disk: a few bytes, then torch's RuntimeError."""
    real, calls = torch.save, {"n": 0}

    def save(obj, f, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] < n:
            return real(obj, f, *args, **kwargs)
        if isinstance(f, (str, Path)):                   # (the code before wrote by file name)
            Path(f).write_bytes(b"PK\x03\x04 partial")
        else:
            f.write(b"PK\x03\x04 partial")
        raise RuntimeError("[enforce fail at inline_container.cc:595] . PytorchStreamWriter failed writing file "
                           "data/3: file write failed")
    return save


def test_a_checkpoint_that_cannot_be_written_stops_training_and_keeps_last_pt(tmp_path, capsys, monkeypatch):
    """Step 2's checkpoint hits a full disk: one line naming the file and saying what last.pt holds, exit 1 (it was
    a RuntimeError traceback and a partial .tmp); last.pt still holds step 1."""
    monkeypatch.setattr(train_mod, "get_config", lambda name: small_config(steps=3, ckpt_every=1))
    monkeypatch.setattr(torch, "save", _torch_save_fails_from_call(3))    # ckpt_000001, last.pt, then ckpt_000002
    run = tmp_path / "run"
    assert main(["train", "--config", "tiny", "--out", str(run), "--data", str(DATA), "--batch-size", "1"]) == 1
    assert _error_lines(capsys.readouterr().err) == [
        f"error: {run / 'ckpt_000002.pt'}: cannot write it (PytorchStreamWriter failed writing file data/3: file write "
        f"failed); no partial file is left; training stopped after step 2 ({run / LAST_NAME} holds step 1)"]
    assert read_checkpoint(run / LAST_NAME)["step"] == 1
    assert sorted(p.name for p in run.iterdir()) == ["ckpt_000001.pt", "config.json", "data.json", LAST_NAME, LOG_NAME]


def _data_copy(dst, scenes):
    """The first `scenes` train scenes of data_tiny, with a manifest that lists just those."""
    import shutil

    from minidetra.data.io import MANIFEST_NAME, read_manifest

    manifest = read_manifest(DATA)
    manifest["splits"] = {"train": manifest["splits"]["train"]}
    entry = manifest["splits"]["train"]
    entry["files"] = entry["files"][:scenes]
    entry["num_scenes"] = scenes
    (dst / "train").mkdir(parents=True)
    for item in entry["files"]:
        shutil.copy(DATA / "train" / item["name"], dst / "train" / item["name"])
    (dst / MANIFEST_NAME).write_text(json.dumps(manifest))
    return dst


def test_a_corrupt_scene_stops_training_before_step_1(tmp_path):
    """The scene that step 3 draws is truncated: the run stops before any step is spent (it used to fail at step 3,
    after two steps were logged)."""
    from minidetra.data.io import DataError

    cfg = small_config(steps=4, batch_size=1)
    data = _data_copy(tmp_path / "data", 4)
    victim = data / "train" / f"scene_{batch_indices(2, 4, 1, cfg.train.seed)[0]:05d}.npz"
    victim.write_bytes(victim.read_bytes()[:1000])
    with pytest.raises(DataError, match=f"{victim.name}: .*corrupt or truncated"):
        train(cfg, tmp_path / "run", data, progress=False)
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == []


def _checkpoint_and_data(tmp_path, splits):
    from minidetra.checkpoint import save_checkpoint
    from minidetra.data.handmade import write_handmade_data
    from minidetra.model.detra import DeTra

    cfg = small_config(steps=1)
    torch.manual_seed(0)
    ckpt = tmp_path / "model.pt"
    save_checkpoint(ckpt, DeTra(cfg.model), cfg, 0)
    return ckpt, write_handmade_data(tmp_path / "data", splits)


def test_evaluate_on_an_empty_split_is_one_line(tmp_path, capsys):
    """It was a ValueError traceback from the metrics ("no blocks to evaluate")."""
    ckpt, data = _checkpoint_and_data(tmp_path, {"train": 1, "val": 0})
    assert main(["evaluate", "--checkpoint", str(ckpt), "--data", str(data), "--split", "val", "--bootstrap", "0"]) == 1
    assert _error_lines(capsys.readouterr().err) == [
        f"error: {data / 'manifest.json'}: split 'val' holds no scenes; nothing to evaluate"]


def test_evaluate_json_on_a_full_disk_keeps_the_previous_file(tmp_path, capsys, monkeypatch):
    from full_disk import NO_SPACE, fill_disk, leftovers

    ckpt, data = _checkpoint_and_data(tmp_path, {"val": 1})
    out_json = tmp_path / "metrics.json"
    out_json.write_text('{"old": true}\n')
    fill_disk(monkeypatch, limit=100, match=lambda name: "metrics.json" in name)
    assert main(["evaluate", "--checkpoint", str(ckpt), "--data", str(data), "--bootstrap", "0",
                 "--json", str(out_json)]) == 1
    assert _error_lines(capsys.readouterr().err) == [
        f"error: {out_json}: cannot write it ({NO_SPACE}); the previous file is kept"]
    assert out_json.read_text() == '{"old": true}\n' and leftovers(tmp_path) == []


def test_a_log_that_cannot_be_appended_to_stops_training_with_one_line(tmp_path, monkeypatch):
    """A full disk while log.jsonl grows: one line naming it (it was an OSError naming no file)."""
    from full_disk import NO_SPACE, fill_disk

    run = tmp_path / "run"
    fill_disk(monkeypatch, limit=64, match=lambda name: name.endswith(LOG_NAME))
    with pytest.raises(TrainingError) as err:
        train(small_config(steps=2), run, DATA, num_scenes=2, progress=False)
    assert str(err.value) == (f"{run / LOG_NAME}: cannot append to it ({NO_SPACE}); training stopped after step 1 "
                              f"(no checkpoint was saved)")
    assert not (run / ".lock").exists()


def test_dataloader_workers_give_the_same_training(tmp_path):
    """`--workers 2`: the batches (rotation augmentation, lane graphs, collate) are built in 2 DataLoader processes,
    each batch a pure function of its step, so the losses and weights are those of the in-process default."""
    cfg = small_config(steps=3)
    runs = [train(cfg, tmp_path / str(workers), DATA, num_scenes=4, progress=False, workers=workers)
            for workers in (0, 2)]
    strip = [[{k: v for k, v in r.items() if k != "elapsed_s"} for r in run] for run in runs]
    assert strip[0] == strip[1]
    a, b = (read_checkpoint(tmp_path / str(workers) / LAST_NAME)["model"] for workers in (0, 2))
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(UsageError, match="--workers"):
        train(cfg, tmp_path / "bad", DATA, workers=-1, progress=False)


def test_train_command_takes_precision_into_the_config_and_keeps_it_on_resume(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(train_mod, "get_config", lambda name: small_config(steps=2))
    run = tmp_path / "run"
    args = ["train", "--config", "tiny", "--out", str(run), "--data", str(DATA)]
    assert main(args + ["--precision", "bf16"]) == 0
    assert read_checkpoint(run / LAST_NAME)["config"].train.precision == "bf16"
    assert json.loads((run / "config.json").read_text())["train"]["precision"] == "bf16"
    assert main(args + ["--resume"]) == 0                                 # left out on resume: as stored
    assert main(args + ["--resume", "--precision", "fp32"]) == 1          # another precision: another run
    assert "another config" in capsys.readouterr().err
    assert tiny().train.precision == "fp32"                                # the presets' default


def test_train_offers_every_config_preset():
    """`--config` took only tiny and paper, so the av2 preset could not be trained from the command line."""
    from minidetra.cli import build_parser
    from minidetra.config import PRESETS

    for name in PRESETS:
        assert build_parser().parse_args(["train", "--config", name, "--out", "run"]).config == name


def test_resume_on_other_training_scenes_is_refused_and_a_moved_folder_is_not(tmp_path):
    """--resume with another --data went on silently with other scenes. The run folder's data.json names the
    train scenes by checksum: other scenes are refused (one line, nothing written), the same scenes in a moved
    folder resume."""
    import shutil

    from minidetra.train import DATA_NAME

    cfg = small_config(steps=3)
    train(cfg, tmp_path / "run", DATA, num_scenes=3, stop_after=1, progress=False)
    record = json.loads((tmp_path / "run" / DATA_NAME).read_text())
    assert record["train_scenes"] == 3 and record["folder"] == str(DATA)
    before = {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir()}
    with pytest.raises(TrainingError, match=r"data\.json: the run was trained on other scenes \(.*data_tiny, 3 "
                                            r"train scenes\); resume it with --data .*data_tiny$"):
        train(cfg, tmp_path / "run", DATA, num_scenes=2, resume=True, progress=False)
    assert {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir()} == before
    moved = tmp_path / "moved"
    shutil.copytree(DATA, moved, ignore=shutil.ignore_patterns("av2", "val"))
    assert train(cfg, tmp_path / "run", moved, num_scenes=3, resume=True, progress=False)[-1]["step"] == 3


def test_scenes_generated_from_seeds_train_exactly_as_their_folder(tmp_path, capsys):
    """`train --generate N` simulates the training scenes from their seeds as the steps draw them (here in a
    DataLoader worker): the same losses, bit for bit, as training on the folder `generate-data` writes from those
    seeds. The two sources are told apart on resume; --generate with --data is one line."""
    from minidetra.data.dataset import GeneratedScenes
    from minidetra.train import DATA_NAME

    assert main(["generate-data", "--split", "train", "--scenes", "3", "--seed", "5", "--out", str(tmp_path / "d")]) == 0
    from minidetra.data.io import load_scene
    on_disk, made = load_scene(tmp_path / "d" / "train" / "scene_00001.npz"), GeneratedScenes(3, 5)[1]
    assert set(made) == set(on_disk) | {"scene_name"} and all(np.array_equal(made[k], on_disk[k]) for k in on_disk)
    cfg = small_config(steps=2)
    folder = train(cfg, tmp_path / "a", tmp_path / "d", progress=False)
    generated = train(cfg, tmp_path / "b", GeneratedScenes(3, 5), progress=False, workers=1)
    drop = lambda rows: [{k: v for k, v in r.items() if k != "elapsed_s"} for r in rows]   # noqa: E731
    assert drop(folder) == drop(generated) and len(folder) == 2
    a, b = (read_checkpoint(tmp_path / name / LAST_NAME)["model"] for name in ("a", "b"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert json.loads((tmp_path / "b" / DATA_NAME).read_text())["folder"] == "generated (base seed 5)"
    capsys.readouterr()
    assert main(["train", "--config", "tiny", "--out", str(tmp_path / "c"), "--generate", "3", "--data", "x"]) == 1
    assert capsys.readouterr().err.strip() == "error: --generate replaces --data: give one of them"


def test_fused_adamw_makes_the_reference_loops_update():
    """build_optimizer's fused kernel against torch's reference AdamW loop, on the tiny model's 707 tensors and
    both weight-decay groups: the same gradients give the same weights after a few steps."""
    from minidetra.model.detra import DeTra
    from minidetra.train import build_optimizer
    cfg = tiny()
    torch.manual_seed(0)
    models = [DeTra(cfg.model), DeTra(cfg.model)]
    models[1].load_state_dict(models[0].state_dict())
    start = [p.detach().clone() for p in models[0].parameters()]
    fused, loop = build_optimizer(models[0], cfg.train), build_optimizer(models[1], cfg.train, fused=False)
    assert fused.param_groups[0]["fused"] and not loop.param_groups[0]["fused"]
    assert [g["weight_decay"] for g in fused.param_groups] == [cfg.train.weight_decay, 0.0]
    gen = torch.Generator().manual_seed(1)
    for _ in range(3):
        grads = [torch.randn(p.shape, generator=gen) for p in models[0].parameters()]
        for model, opt in zip(models, (fused, loop)):
            for p, g in zip(model.parameters(), grads):
                p.grad = g.clone()
            opt.step()
    for (name, a), b in zip(models[0].named_parameters(), models[1].parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=name)
    assert all(not torch.equal(p, p0) for p, p0 in zip(models[0].parameters(), start))   # every tensor moved


def test_a_run_started_with_the_loop_optimizer_resumes_with_it(tmp_path, monkeypatch):
    """A run from before the fused kernel (its checkpoint's optimiser state says fused=False) resumes with torch's
    loop, so its resumed steps are the ones it would have taken."""
    cfg = small_config(steps=4)
    reference = train_mod.build_optimizer
    monkeypatch.setattr(train_mod, "build_optimizer", lambda model, tc: reference(model, tc, fused=False))
    whole = train(cfg, tmp_path / "a", DATA, num_scenes=3, progress=False)
    train(cfg, tmp_path / "b", DATA, num_scenes=3, stop_after=2, progress=False)
    monkeypatch.setattr(train_mod, "build_optimizer", reference)          # today's default: fused
    seen = []
    step = torch.optim.AdamW.step
    monkeypatch.setattr(torch.optim.AdamW, "step", lambda self, *a, **k: (seen.append(
        self.param_groups[0]["fused"]), step(self, *a, **k))[1])
    part2 = train(cfg, tmp_path / "b", DATA, num_scenes=3, resume=True, progress=False)
    assert seen == [False, False]
    drop = ("elapsed_s",)
    assert [{k: v for k, v in r.items() if k not in drop} for r in part2[-2:]] == \
        [{k: v for k, v in r.items() if k not in drop} for r in whole[-2:]]

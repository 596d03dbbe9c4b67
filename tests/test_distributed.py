"""Data-parallel training (minidetra/distributed.py) on 2 CPU processes with gloo: the DDP equivalence proof.

One `torch.multiprocessing.spawn` of 2 ranks (module fixture `ranks`, ~20 s) does three things, and the tests read
what each rank wrote:
1. `GlobalBatchNorm2d` on a batch split over the ranks vs `nn.BatchNorm2d` on the whole batch;
2. a training of 3 steps of global batch 4 (2 scenes per rank, with tiny's rotation augmentation), stopped after
   step 2 and resumed, vs one process over the same global batches;
3. the `train` command with a NaN in rank 1's forward pass at step 2: both ranks stop, one message;
4. 3 steps of the tiny preset itself (without dropout), one scene per rank, vs one process: at step 1 rank 0's scene
   has no left/right-neighbour lanes, so its map encoder leaves those edge MLPs unused while rank 1's uses them (the
   collective mismatch that `find_unused_parameters` prevents, minidetra/distributed.py).
"""
from __future__ import annotations

import dataclasses as dc
import io
import json
import os
import socket
import sys
from contextlib import redirect_stderr
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn

from minidetra.checkpoint import read_checkpoint
from minidetra.config import tiny
from minidetra.train import LAST_NAME, LOG_NAME, train
from test_train import DATA, small_config

STEPS, BATCH, SCENES = 3, 4, 8


def ddp_config():
    """test_train's small config with a global batch of 4, and without dropout: each rank draws its own dropout
    masks, which one process cannot draw (minidetra/distributed.py), so only a dropout-free run can be equal."""
    cfg = small_config(steps=STEPS, batch_size=BATCH)                     # tiny's rotation augmentation stays on
    # ... but without its quarter turns: with them, step 2's gradient norm differs by 0.5 % (measured), where
    # everything else agrees to 1e-5. Step 1 agrees, so the ranks see the same scenes; a quarter-turned scene keeps
    # its exact grid coordinates, and there the last-bit differences of the ranks' summed gradients after step 1
    # can flip a discrete choice (NMS, top-N, matching): a sensitivity of this comparison, not a DDP difference.
    cfg = dc.replace(cfg, train=dc.replace(cfg.train, augment_quarter=0.0))
    # The header's direction branch is off for the same reason: which end of a box is the front is a discrete
    # choice too (a sign of d . heading near 0 in an untrained header). With it, step 3's gradient norm differed by
    # 1.2e-4 (relative) and a stem weight by more than 1e-4; without it, every logged value agrees to 4e-6 and every
    # weight to 3e-5 (measured). The tiny-preset test below runs DDP with the branch.
    model = dc.replace(cfg.model, direction_head=False, lidar=dc.replace(cfg.model.lidar, dropout=0.0))
    return dc.replace(cfg, model=model)


def tiny_config():
    """The tiny preset, 3 steps of global batch 2, no dropout."""
    cfg = tiny()
    return dc.replace(cfg, model=dc.replace(cfg.model, lidar=dc.replace(cfg.model.lidar, dropout=0.0)),
                      train=dc.replace(cfg.train, steps=3, batch_size=2, log_every=1))


class _NanOnRank1(torch.nn.Module):
    """Stands in for DeTra in `minidetra.train`: the real model, whose forward on rank 1 turns the Laplacian scales
    of the last block into NaN at its 2nd call (a blow-up in one rank's share of the batch)."""

    calls = 0

    def __new__(cls, cfg):
        from minidetra.model.detra import DeTra

        model = DeTra(cfg)
        real = model.forward

        def forward(batch):
            out = real(batch)
            _NanOnRank1.calls += 1
            if dist.get_rank() == 1 and _NanOnRank1.calls == 2:
                out["blocks"][-1]["scale"] = out["blocks"][-1]["scale"] * float("nan")
            return out

        model.forward = forward
        return model


def _rank(rank: int, world: int, port: int, folder: str) -> None:
    """One rank of the spawn: the three parts of the module docstring; results go to folder/rank<r>.pt."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    dist.init_process_group("gloo")
    folder = Path(folder)
    result = {}
    try:
        # 1) global-batch BatchNorm: rank r holds rows 3r .. 3r + 2 of one batch of 6
        from minidetra.distributed import GlobalBatchNorm2d
        x = torch.randn(6, 5, 4, 3, generator=torch.Generator().manual_seed(0)) * 3 + 1
        bn = GlobalBatchNorm2d(5)
        with torch.no_grad():
            bn.weight.uniform_(0.5, 1.5, generator=torch.Generator().manual_seed(1))
        local = x[3 * rank:3 * rank + 3].clone().requires_grad_(True)
        y = bn(local)
        (y * torch.arange(y.numel()).reshape(y.shape).sin()).sum().backward()   # a loss that weights every output
        result["bn"] = {"y": y.detach(), "x_grad": local.grad, "w_grad": bn.weight.grad, "b_grad": bn.bias.grad,
                        "state": bn.state_dict()}
        # 2) train, stop after 2 steps, resume
        cfg = ddp_config()
        first = train(cfg, folder / "ddp", DATA, num_scenes=SCENES, stop_after=2, progress=False)
        second = train(cfg, folder / "ddp", DATA, num_scenes=SCENES, resume=True, progress=False)
        result["records"] = first + second
        # 3) the train command, with a NaN in rank 1's forward at step 2
        import minidetra.train as train_mod
        from minidetra.cli import main
        real_get_config, real_detra = train_mod.get_config, train_mod.DeTra
        train_mod.get_config = lambda name: dc.replace(cfg, train=dc.replace(cfg.train, steps=4))
        train_mod.DeTra = _NanOnRank1
        err = io.StringIO()
        with redirect_stderr(err):
            result["exit"] = main(["train", "--config", "tiny", "--out", str(folder / "nan"), "--data", str(DATA)])
        result["stderr"] = err.getvalue()
        # 4) the tiny preset, one scene per rank
        train_mod.get_config, train_mod.DeTra = real_get_config, real_detra
        result["tiny"] = train(tiny_config(), folder / "tiny", DATA, progress=False)
    finally:
        dist.destroy_process_group()
        torch.save(result, folder / f"rank{rank}.pt")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ranks(tmp_path_factory):
    """Run the 2 ranks once; the results of rank 0 and rank 1, and the folder."""
    folder = tmp_path_factory.mktemp("ddp")
    os.environ["OMP_NUM_THREADS"] = "1"                   # inherited by the spawned ranks: one thread each
    mp.spawn(_rank, args=(2, _free_port(), str(folder)), nprocs=2, join=True)
    return [torch.load(folder / f"rank{r}.pt", weights_only=True) for r in range(2)], folder


def test_global_batchnorm_equals_batchnorm_on_the_whole_batch(ranks):
    results, _ = ranks
    x = torch.randn(6, 5, 4, 3, generator=torch.Generator().manual_seed(0)) * 3 + 1
    bn = nn.BatchNorm2d(5)
    with torch.no_grad():
        bn.weight.uniform_(0.5, 1.5, generator=torch.Generator().manual_seed(1))
    whole = x.clone().requires_grad_(True)
    y = bn(whole)
    (y * torch.cat([torch.arange(y[:3].numel()).reshape(y[:3].shape).sin()] * 2)).sum().backward()
    got = [r["bn"] for r in results]
    torch.testing.assert_close(torch.cat([g["y"] for g in got]), y.detach())
    torch.testing.assert_close(torch.cat([g["x_grad"] for g in got]), whole.grad)
    # each rank's parameter gradient is its share of the loss's; DDP adds them up (and divides by W)
    torch.testing.assert_close(got[0]["w_grad"] + got[1]["w_grad"], bn.weight.grad)
    torch.testing.assert_close(got[0]["b_grad"] + got[1]["b_grad"], bn.bias.grad)
    for key, value in bn.state_dict().items():           # running statistics of the whole batch, on both ranks
        for g in got:
            torch.testing.assert_close(g["state"][key], value)


def test_two_ranks_train_as_one_process_over_the_same_global_batches(ranks, tmp_path):
    results, folder = ranks
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        one = train(ddp_config(), tmp_path / "one", DATA, num_scenes=SCENES, progress=False)
    finally:
        torch.set_num_threads(threads)
    logged = [json.loads(line) for line in (folder / "ddp" / LOG_NAME).read_text().splitlines()]
    assert [r["step"] for r in logged] == [1, 2, 3] == [r["step"] for r in one]
    for rank in results:            # every rank holds the global batch's loss terms, as rank 0 logged them
        assert [r["total"] for r in rank["records"]] == [r["total"] for r in logged]
    worst = 0.0
    for a, b in zip(logged, one):
        assert set(a) == set(b)
        for key in a:
            if key != "elapsed_s":
                assert a[key] == pytest.approx(b[key], rel=1e-4, abs=1e-5), f"step {a['step']}: {key}"
                worst = max(worst, abs(a[key] - b[key]))
    ddp = read_checkpoint(folder / "ddp" / LAST_NAME)
    ref = read_checkpoint(tmp_path / "one" / LAST_NAME)
    assert ddp["step"] == ref["step"] == STEPS and set(ddp["model"]) == set(ref["model"])   # plain DeTra keys
    # Weights and BatchNorm statistics. AdamW's first steps move each weight by about lr * sign(gradient), whatever
    # the gradient's size: where a gradient is nearly 0, float-order differences move a weight by a part of lr =
    # 2e-3 (4 of the 254,677 values by 1e-5 .. 5e-5 when this was written). So: within lr / 20.
    for key, value in ref["model"].items():
        torch.testing.assert_close(ddp["model"][key], value, rtol=0, atol=1e-4, msg=key)
    gap = max(float((ddp["model"][k].double() - v.double()).abs().max()) for k, v in ref["model"].items()
              if v.is_floating_point())
    print(f"\nDDP (2 ranks) vs one process: max logged-value difference {worst:.2e}, max weight difference {gap:.2e}",
          file=sys.stderr)


def test_a_nan_on_one_rank_stops_both_with_one_message(ranks):
    results, folder = ranks
    assert [r["exit"] for r in results] == [1, 1]
    errors = [line for line in results[0]["stderr"].splitlines() if "error" in line]     # besides the bar
    assert len(errors) == 1 and errors[0].startswith("error: step 2: loss term") and "nan" in errors[0], errors
    assert results[1]["stderr"] == ""                                     # rank 1: no bar, no message
    log = (folder / "nan" / LOG_NAME).read_text().splitlines()
    assert [json.loads(line)["step"] for line in log] == [1]              # nothing logged after step 1


def test_the_tiny_preset_on_two_ranks_of_one_scene_each_equals_one_process(ranks, tmp_path):
    """Step 1 agrees as closely as above, with rank 0's edge MLPs unused. Later steps agree less: tiny's header keeps
    256 pixels for NMS and its boxes are matched one to one, and such discrete choices turn float-order differences
    of the weights into other boxes (as the replay in tests/test_results.py says of thread counts); measured when this
    was written: loss terms within 1e-5 at step 1, total loss within 0.4 % at steps 2 and 3."""
    results, folder = ranks
    first, second = (r["tiny"] for r in results)
    assert [r["total"] for r in first] == [r["total"] for r in second]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        one = train(tiny_config(), tmp_path / "one", DATA, progress=False)
    finally:
        torch.set_num_threads(threads)
    assert [r["step"] for r in first] == [r["step"] for r in one] == [1, 2, 3]
    for key in first[0]:
        if key != "elapsed_s":
            assert first[0][key] == pytest.approx(one[0][key], rel=1e-4, abs=1e-5), f"step 1: {key}"
    for a, b in zip(first[1:], one[1:]):
        assert a["total"] == pytest.approx(b["total"], rel=0.01), f"step {a['step']}"


@pytest.mark.slow
def test_ctrl_c_to_torchrun_stops_every_rank_between_steps_and_keeps_a_checkpoint(tmp_path):
    """A Ctrl-C at the terminal reaches torchrun and both ranks (one process group). The ranks agree to stop after
    the same step, rank 0 saves it and says so; nothing is left running and last.pt holds a whole step."""
    import signal
    import subprocess
    import sys
    import time

    from minidetra.checkpoint import read_checkpoint

    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                             "--master_port", str(_free_port()), "-m", "minidetra", "train", "--config", "tiny",
                             "--out", str(out), "--data", str(DATA), "--steps", "500", "--batch-size", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True, env=env)
    try:
        deadline = time.monotonic() + 240
        while not (out / "log.jsonl").is_file() or not (out / "log.jsonl").read_text().strip():
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            assert time.monotonic() < deadline, "no step was logged"
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGINT)                     # what the terminal does on Ctrl-C
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode != 0
    lines = [line for line in err.splitlines() if "interrupted at step" in line]
    assert len(lines) == 1, err[-3000:]                     # rank 0 alone says it
    step = int(lines[0].split("interrupted at step ")[1].split()[0])
    assert read_checkpoint(out / "last.pt")["step"] == step >= 2
    assert not (out / ".lock").exists()
    deadline = time.monotonic() + 20                         # every rank has ended (a moment after torchrun)
    while True:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        assert time.monotonic() < deadline, "a rank is still running"
        time.sleep(0.1)

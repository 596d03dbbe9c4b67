"""Where the time of one `tiny` training step goes.

    python -m minidetra bench train [--data DIR] [--threads 2] [--steps 5] [--checkpoint CKPT] [--compare REV]
                                    [--queries N] [--device cpu] [--precision fp32]

Prints, for the real training step of `minidetra.train` (a batch of the preset's size, augmented as in
training, forward, loss, backward, gradient clipping, AdamW, schedule):

* **scenes/s** and seconds per step (median over ``--steps`` steps after one warm-up step; each step sees a new
  batch and its stages are stamped inside it, so the steps are timed with `time.perf_counter`, not with
  `timing.time_call`, which repeats one unchanged call);
* **time per stage**: data (augmentation, lane graphs, collate), LiDAR encoder, map encoder, header + NMS (the
  header's convolutions, NMS, top-N and the initial volumes), every layer of every refinement block (L, M, T, F,
  O) and its pose update, loss (matching included), backward, optimiser. A forward stage is the time from its
  module's start to the next stage's start (forward pre-hooks), so the stages add up to the whole forward pass;
* **GFLOP per step** counted by `torch.utils.flop_counter.FlopCounterMode` over forward + backward (it counts
  matrix products, convolutions and attention -- the arithmetic that matters -- not element-wise ops), and the
  achieved **GFLOP/s** as a share of this machine's own fp32 matrix-product rate, measured here at the same
  thread count on a 2048 x 2048 product (the minimum of `timing.time_call`);
* with ``--compare REV``: the same step (fixed batches, no augmentation, only APIs every revision has) timed
  for git revision REV, checked out in a temporary worktree, and for the working tree, alternately (A B A B) in
  fresh processes, and the ratio of their scenes/s. This machine's absolute speed drifts between runs; a ratio
  measured side by side does not.

``--device`` and ``--precision`` time the step where and as `train --device/--precision` runs it
(`minidetra.devices`: bf16 autocasts the forward pass, the loss stays fp32); the matmul rate is then the device's at
that precision (bf16 products for bf16), and on a GPU every stamp waits for the device (`torch.cuda.synchronize`).

``--queries N`` times the preset with N object queries instead of its own (`ModelConfig.num_queries`), in both
trees with ``--compare``: the tiny preset had 32 until its checkpoint was retrained with 16, so ``--queries 32``
compares a revision from before with the same model.

``--checkpoint`` starts from trained weights: a trained header keeps many overlapping boxes near each car, so NMS
and matching cost more than with the untrained weights of the default.

This is a benchmark, not a test: nothing here asserts. Speed figures belong here, never in timed unit tests.
"""
from __future__ import annotations

import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from minidetra.benchmarks.timing import time_call
from minidetra.config import get_config

# The step that --compare times in both trees: only names every revision of minidetra has had since the first.
_COMPARE_STEP = r"""
import dataclasses, json, sys, time, torch
from minidetra.config import get_config
from minidetra.data.dataset import SceneDataset, collate_scenes
from minidetra.losses import total_loss
from minidetra.map.lane_graph import LaneGraphTransform
from minidetra.model.detra import DeTra
from minidetra.train import build_optimizer
data, steps, threads = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
torch.set_num_threads(threads)
cfg = get_config("tiny"); torch.manual_seed(0)
if len(sys.argv) > 4:
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, num_queries=int(sys.argv[4])))
model = DeTra(cfg.model).train(); opt = build_optimizer(model, cfg.train)
ds = SceneDataset(data, "train", transform=LaneGraphTransform(cfg.model.map))
bs = cfg.train.batch_size
batches = [collate_scenes([ds[(bs * k + i) % len(ds)] for i in range(bs)]) for k in range(steps + 1)]
def step(batch):
    loss, _ = total_loss(model(batch), batch, cfg)
    opt.zero_grad(set_to_none=True); loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip); opt.step()
step(batches[0])
times = []
for batch in batches[1:]:
    t = time.perf_counter(); step(batch); times.append(time.perf_counter() - t)
print(json.dumps({"step_s": sorted(times)[len(times) // 2], "batch_size": bs}))
"""


def with_queries(cfg, num_queries: int | None):
    """`cfg` with `num_queries` object queries (None: as it is)."""
    if num_queries is None:
        return cfg
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, num_queries=num_queries))


def matmul_rate(threads: int, n: int = 2048, repeats: int = 3, device: torch.device | str = "cpu",
                precision: str = "fp32") -> float:
    """This machine's matrix-product rate (GFLOP/s) at `threads` threads on `device`, in fp32 or bf16: best of
    `repeats` n x n products (`torch.utils.benchmark` waits for a GPU)."""
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    a, b = (torch.randn(n, n, device=device, dtype=dtype) for _ in range(2))
    return 2 * n ** 3 / time_call(lambda: a @ b, runs=repeats, threads=threads).min / 1e9


def _wait(device: torch.device) -> None:
    """Wait for the device to finish its queued work (a GPU computes asynchronously), before a time stamp."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _stage_modules(model: torch.nn.Module) -> list[tuple[str, torch.nn.Module]]:
    """The modules that start each forward stage, in the order `DeTra.forward` runs them."""
    stages = [("lidar encoder", model.lidar_encoder)]
    if model.map_encoder is not None:
        stages.append(("map encoder", model.map_encoder))
    stages.append(("header + NMS", model.header))
    for i, block in enumerate(model.blocks, start=1):
        stages += [(f"block {i} {letter}", layer) for letter, layer in zip(block.order, block.layers)]
        stages.append((f"block {i} pose update", block.pose_update))
    return stages


class StageClock:
    """Forward pre-hooks that stamp the start of every stage; `durations()` turns one forward into seconds."""

    def __init__(self, model: torch.nn.Module, device: torch.device = torch.device("cpu")) -> None:
        self.stamps: list[tuple[str, float]] = []
        self.handles = []
        self.device = device
        for name, module in _stage_modules(model):
            self.handles.append(module.register_forward_pre_hook(lambda _m, _a, name=name: self.stamp(name)))
        self.handles.append(model.register_forward_hook(lambda _m, _a, _o: self.stamp("end")))

    def stamp(self, name: str) -> None:
        _wait(self.device)
        self.stamps.append((name, time.perf_counter()))

    def durations(self) -> dict[str, float]:
        """Seconds per stage of the last forward pass (a stage ends where the next one starts)."""
        out = {name: nxt - t for (name, t), (_, nxt) in zip(self.stamps, self.stamps[1:])}
        self.stamps.clear()
        return out

    def remove(self) -> None:
        for handle in self.handles:
            handle.remove()


def bench_train(data: Path, threads: int = 2, steps: int = 5, checkpoint: Path | None = None,
                device: str | torch.device = "cpu", precision: str = "fp32",
                num_queries: int | None = None) -> dict:
    """Time `steps` training steps stage by stage (after one warm-up step) and count their FLOPs; the weights are
    the seeded initial ones, or a tiny `checkpoint`'s; on `device`, in `precision` ("fp32" or "bf16"); with
    `num_queries` object queries instead of the preset's."""
    from torch.utils.flop_counter import FlopCounterMode

    from minidetra.data.augment import SceneAugment
    from minidetra.data.dataset import SceneDataset
    from minidetra.devices import as_fp32, autocast_forward, check_precision, resolve_device, to_device
    from minidetra.losses import total_loss
    from minidetra.map.lane_graph import LaneGraphTransform
    from minidetra.model.detra import DeTra
    from minidetra.train import SceneCache, batch_indices, build_optimizer, cosine_schedule

    device = resolve_device(device) if isinstance(device, str) else device
    check_precision(precision, device)
    torch.set_num_threads(threads)
    cfg = with_queries(get_config("tiny"), num_queries)
    tc = cfg.train
    torch.manual_seed(tc.seed)
    model = DeTra(cfg.model).train()
    if checkpoint is not None:
        from minidetra.checkpoint import load_model
        model.load_state_dict(load_model(checkpoint)[0].state_dict())
    model.to(device)

    def forward(batch: dict) -> dict:
        with autocast_forward(model, device, precision):
            return as_fp32(model(batch))                       # the loss in fp32, as in training
    optimizer = build_optimizer(model, tc)
    scheduler = cosine_schedule(optimizer, tc.steps)
    dataset = SceneDataset(data, "train")
    augment = SceneAugment.for_training(dataset.world, tc)
    scenes = SceneCache(dataset, LaneGraphTransform(cfg.model.map), augment=augment, seed=tc.seed)
    for s in range(steps + 1):                                 # load every scene once, untimed
        for i in batch_indices(s, len(scenes), tc.batch_size, tc.seed):
            scenes.scene(i, s, 0)
    clock = StageClock(model, device)

    def now() -> float:
        _wait(device)
        return time.perf_counter()

    per_step: list[dict[str, float]] = []
    for s in range(steps + 1):
        t0 = now()
        batch = to_device(scenes.batch(batch_indices(s, len(scenes), tc.batch_size, tc.seed), s), device)
        t1 = now()
        outputs = forward(batch)
        t2 = now()
        loss, _ = total_loss(outputs, batch, cfg)
        t3 = now()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        t4 = now()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        optimizer.step()
        scheduler.step()
        t5 = now()
        row = {"data": t1 - t0, **clock.durations(), "loss": t3 - t2, "backward": t4 - t3, "optimiser": t5 - t4,
               "step": t5 - t0, "forward": t2 - t1}
        if s > 0:                                              # step 0 is the warm-up
            per_step.append(row)
    clock.remove()
    stages = {k: statistics.median(r[k] for r in per_step) for k in per_step[0]}
    batch = to_device(scenes.batch(batch_indices(0, len(scenes), tc.batch_size, tc.seed), 0), device)
    with FlopCounterMode(display=False) as counter:
        loss, _ = total_loss(forward(batch), batch, cfg)
        loss.backward()
    gflop = counter.get_total_flops() / 1e9
    rate = matmul_rate(threads, device=device, precision=precision)
    return {"threads": threads, "device": str(device), "precision": precision, "batch_size": tc.batch_size,
            "steps": steps, "stages_s": stages,
            "scenes_per_s": tc.batch_size / stages["step"], "gflop_per_step": gflop,
            "gflop_per_s": gflop / stages["step"], "matmul_gflop_per_s": rate}


def compare(rev: str, data: Path, threads: int = 2, steps: int = 5, rounds: int = 2,
            num_queries: int | None = None) -> dict:
    """scenes/s of git revision `rev` and of the working tree, measured alternately in fresh processes; with
    `num_queries` object queries in both instead of each tree's preset's."""
    root = Path(__file__).resolve().parents[2]
    with tempfile.TemporaryDirectory(prefix="minidetra-bench-") as tmp:
        old = Path(tmp) / "tree"
        subprocess.run(["git", "-C", str(root), "worktree", "add", "--detach", str(old), rev], check=True,
                       capture_output=True)
        queries = [] if num_queries is None else [str(num_queries)]
        try:
            times: dict[str, list[float]] = {rev: [], "working tree": []}
            for _ in range(rounds):
                for name, tree in ((rev, old), ("working tree", root)):
                    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": str(threads)}
                    done = subprocess.run([sys.executable, "-c", _COMPARE_STEP, str(Path(data).resolve()),
                                           str(steps), str(threads)] + queries, cwd=tree, env=env, check=True,
                                          capture_output=True, text=True)
                    times[name].append(json.loads(done.stdout.strip().splitlines()[-1])["step_s"])
        finally:
            subprocess.run(["git", "-C", str(root), "worktree", "remove", "--force", str(old)], check=False,
                           capture_output=True)
    bs = get_config("tiny").train.batch_size
    best = {name: min(t) for name, t in times.items()}
    return {"rev": rev, "step_s": times, "scenes_per_s": {name: bs / t for name, t in best.items()},
            "speedup": best[rev] / best["working tree"]}


def print_report(result: dict) -> None:
    stages = result["stages_s"]
    where = f"{result.get('device', 'cpu')} {result.get('precision', 'fp32')}"
    print(f"tiny training step ({where}), batch {result['batch_size']}, {result['threads']} thread(s), median of "
          f"{result['steps']} steps: {stages['step']:.3f} s/step = {result['scenes_per_s']:.2f} scenes/s")
    forward = stages["forward"]
    for name, value in stages.items():
        if name in ("step", "forward"):
            continue
        share = f"{100 * value / forward:5.1f} % of forward" if name not in (
            "data", "loss", "backward", "optimiser") else ""
        print(f"  {name:24s} {1000 * value:8.1f} ms  {share}")
    print(f"  {'forward (sum)':24s} {1000 * forward:8.1f} ms")
    print(f"GFLOP per step (forward + backward, FlopCounterMode): {result['gflop_per_step']:.1f}; "
          f"{result['gflop_per_s']:.1f} GFLOP/s = {100 * result['gflop_per_s'] / result['matmul_gflop_per_s']:.0f} % "
          f"of this machine's {result.get('precision', 'fp32')} matmul rate ({result['matmul_gflop_per_s']:.0f} "
          f"GFLOP/s at {result['threads']} threads)")


def print_compare(cmp: dict, threads: int, steps: int) -> None:
    """Print a `compare` result on one line."""
    print(f"side by side ({threads} threads, best of 2 alternating runs of {steps} steps): "
          + ", ".join(f"{name} {v:.2f} scenes/s" for name, v in cmp["scenes_per_s"].items())
          + f"; speed-up {cmp['speedup']:.2f}x")

"""Training DeTra end to end in one stage (paper §3.3 "Learning", §4 "Implementation details"; SPEC §3, §8).

    python -m minidetra train --config {tiny,paper,av2} --out RUN_DIR [--data DIR | --generate N] [--steps N] [--resume]
                              [--batch-size B] [--seed S] [--device cpu] [--precision fp32] [--workers 0]
    torchrun --nproc_per_node W -m minidetra train ...        # W processes, data parallel (minidetra.distributed)

One step: a batch of scenes -> `DeTra` -> L = L_init + sum_i (L_det^(i) + alpha L_for^(i)) (`total_loss`) ->
backward -> gradient clipping -> AdamW step -> cosine learning-rate decay. What the run leaves in RUN_DIR:

* ``log.jsonl`` -- one JSON object per logged step: ``step`` (steps done), ``lr``, ``grad_norm``, ``elapsed_s``
  and every loss term of `total_loss` ("init/cls", "block1/det_giou", ..., "total").
* ``ckpt_XXXXXX.pt`` every ``ckpt_every`` steps and ``last.pt`` (the latest, also written at the end and on
  Ctrl-C / SIGTERM, which stop training between two steps: the command then exits 130 with "interrupted at step
  k; ... resume with --resume") -- see `minidetra.checkpoint`.
* ``.lock`` while a training runs (its process id): a second `train` into the same folder is refused.
* ``config.json`` -- the full config of the run.
* ``data.json`` -- its data folder and train scenes (count and a checksum over theirs): ``--resume`` on other
  scenes is refused (the same scenes in a moved folder are fine).

Reproducibility: the seed fixes the initial weights (torch's generator is seeded before the model is built),
dropout (the same generator; its state is checkpointed) and the order of the scenes (`batch_indices` is a pure
function of seed and step). Hence the same seed gives the same losses, and ``--resume`` continues exactly where
the run stopped: the resumed steps produce the losses the uninterrupted run would have produced (on the same
machine and thread count: float reductions are not bit-identical across thread counts).

Beyond one CPU process (the default above; none of this changes it): ``--device`` and ``--precision``
(`minidetra.devices`: bf16 autocasts the forward pass, the loss is computed in fp32); ``--workers W`` builds the
batches (augmentation, lane graphs, collate) in W DataLoader processes -- the same batches, since each is a pure
function of its step; ``torchrun`` runs data-parallel ranks (`minidetra.distributed`: each rank takes its share of the
same global batches, the loss is the global batch's, only rank 0 writes RUN_DIR). Such runs reseed torch's generator
before every step from (seed, step, rank) (`_reseed_dropout`): a CUDA generator is not in the checkpoint, and ranks
must not draw the same dropout masks; a resumed run then draws the masks it would have drawn.

A non-finite loss term or gradient norm stops training with a `TrainingError` naming the step and the term;
nothing after the last good checkpoint is saved. A checkpoint that cannot be written (a full disk) stops it too,
with one line naming the file and the reason; the previous ``last.pt`` is kept. Every scene of the split is
loaded and checked before step 1, so a bad scene stops the run before any step is spent.

Differences from the paper: batch 4 and 5000 steps at `tiny` instead of batch 16 and 240k steps, on scenes
rotated about the ego at random (`TrainConfig.augment_rotate`; the paper describes no augmentation); AdamW's weight
decay is applied to weight matrices and conv kernels only, not to biases, norms and the query parameters
(the nanoGPT convention; the paper does not say). No learning-rate warm-up (the paper mentions none).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import math
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import torch
from torch import nn

from minidetra.atomic import WriteError, failure_reason, write_text_atomic
from minidetra.checkpoint import read_checkpoint, restore_training_state, save_checkpoint
from minidetra.config import PRESETS, Config, TrainConfig, get_config, to_dict, waypoint_mismatch
from minidetra.data.augment import SceneAugment
from minidetra.data.dataset import GeneratedScenes, SceneDataset, collate_scenes
from minidetra.data.io import MANIFEST_NAME, DataError
from minidetra.devices import add_device_options, as_fp32, autocast_forward, check_precision, resolve_device, \
    to_device
from minidetra.distributed import Ranks, data_parallel, process_group, rank_from_environment
from minidetra.errors import Interrupted, MinidetraError, UsageError
from minidetra.losses import total_loss
from minidetra.map.lane_graph import LaneGraphTransform
from minidetra.model.detra import DeTra

LOG_NAME, LAST_NAME, CONFIG_NAME = "log.jsonl", "last.pt", "config.json"
MAX_SEED = 2 ** 32 - 1   # batch_indices seeds torch with seed * 1_000_003 + epoch, which must fit in 64 bits


class TrainingError(MinidetraError, RuntimeError):
    """Training cannot go on (non-finite loss, unusable run folder); the message is one line."""


FUSED_DEVICES = ("cpu", "cuda")   # where torch's fused AdamW kernel runs (`build_optimizer`)


def build_optimizer(model: nn.Module, cfg: TrainConfig, fused: bool = True) -> torch.optim.AdamW:
    """AdamW with weight decay on tensors of >= 2 dims (weights, kernels) and none on biases / norms / 1-D.

    `fused` (where the parameters live on a device of `FUSED_DEVICES`) picks torch's fused AdamW kernel: one
    multi-threaded pass over all parameters instead of a few element-wise operators per tensor (the tiny model
    has 707 tensors; on a 2-core AVX2 EPYC the update took 33 ms of a 1.1 s step, fused 7 ms). The update is
    AdamW's all the same; ``fused=False`` is torch's reference loop, and `tests/test_train.py` checks that both
    give the same weights. A resumed run keeps the kernel it was started with (the checkpoint's optimiser state
    names it).
    """
    decay = [p for p in model.parameters() if p.requires_grad and p.dim() >= 2 and not _is_query_param(model, p)]
    ids = {id(p) for p in decay}
    no_decay = [p for p in model.parameters() if p.requires_grad and id(p) not in ids]
    fused = fused and all(p.device.type in FUSED_DEVICES and p.dtype == torch.float32 for p in decay + no_decay)
    return torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr, fused=fused)


def _is_query_param(model: nn.Module, p: torch.Tensor) -> bool:
    """The learnable mode / time parameters of the query volume are embeddings: no weight decay."""
    volume = getattr(model, "query_volume", None)
    return volume is not None and any(p is q for q in volume.parameters())


def cosine_schedule(optimizer: torch.optim.Optimizer, total_steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    """Learning rate lr * (1 + cos(pi * step / total_steps)) / 2: from lr at step 0 to 0 at the last step."""
    def factor(step: int) -> float:
        return 0.5 * (1.0 + math.cos(math.pi * min(step, total_steps) / max(total_steps, 1)))
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def batch_indices(step: int, num_scenes: int, batch_size: int, seed: int) -> list[int]:
    """Scene indices of batch `step`: the scenes are read epoch after epoch, each epoch in a fresh random order.

    A pure function of (step, num_scenes, batch_size, seed), so a resumed run reads the same batches. The
    order of epoch e is a permutation drawn from a generator seeded with (seed, e). A batch may straddle two
    epochs; it never holds a scene twice unless batch_size > num_scenes.
    """
    out = []
    for k in range(step * batch_size, (step + 1) * batch_size):
        epoch, pos = divmod(k, num_scenes)
        g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
        out.append(int(torch.randperm(num_scenes, generator=g)[pos]))
    return out


class SceneCache:
    """The training scenes, loaded once and kept in memory, and the batches made of them.

    `batch(indices, step, first)` augments each scene (when `augment` is given) with the seed (train seed, step,
    position in the batch; `first` is the position of indices[0], for a rank's share of a global batch) -- a pure
    function of the step, so a resumed run sees the same augmented batches -- then builds its lane graph
    (`lane_graph`, e.g. `LaneGraphTransform`) and collates. Without augmentation the lane graphs are cached too.
    """

    def __init__(self, dataset: SceneDataset | GeneratedScenes, lane_graph: Callable[[dict], dict],
                 limit: int | None = None, augment: SceneAugment | None = None, seed: int = 0) -> None:
        self.dataset, self.lane_graph, self.augment, self.seed = dataset, lane_graph, augment, seed
        self.size = len(dataset) if limit is None else min(limit, len(dataset))
        self.keep = not isinstance(dataset, GeneratedScenes)   # generated scenes are simulated again when drawn
        self._scenes: dict[int, dict] = {}

    def __len__(self) -> int:
        return self.size

    def load_all(self) -> None:
        """Load (and so validate) every scene now: a bad scene file stops the run before step 1, not at the
        step that first draws it. The scenes are cached as `scene` would cache them."""
        for index in range(self.size):
            self._load(index)

    def _load(self, index: int) -> dict:
        if index in self._scenes:
            return self._scenes[index]
        raw = self.dataset[index]
        scene = raw if self.augment is not None else self.lane_graph(raw)
        if self.keep:
            self._scenes[index] = scene
        return scene

    def scene(self, index: int, step: int, position: int) -> dict:
        cached = self._load(index)
        if self.augment is None:
            return cached
        return self.lane_graph(self.augment(cached, (self.seed, step, position)))

    def batch(self, indices: list[int], step: int = 0, first: int = 0) -> dict[str, Any]:
        return collate_scenes([self.scene(i, step, first + k) for k, i in enumerate(indices)])


class StepBatches(torch.utils.data.Dataset):
    """Item `step`: this rank's share of the global batch of `step` (`batch_indices`), augmented and collated by
    `SceneCache.batch` -- what a DataLoader worker builds with ``--workers``. A pure function of the step."""

    def __init__(self, scenes: SceneCache, tc: TrainConfig, ranks: Ranks) -> None:
        # only the rank's place: a worker process need not (and cannot) receive the process group or the device
        self.scenes, self.tc, self.ranks = scenes, tc, Ranks(ranks.rank, ranks.world)

    def __len__(self) -> int:
        return self.tc.steps

    def __getitem__(self, step: int) -> dict[str, Any]:
        indices, first = self.ranks.share(batch_indices(step, len(self.scenes), self.tc.batch_size, self.tc.seed))
        return self.scenes.batch(indices, step, first)


def first_non_finite(terms: dict[str, torch.Tensor]) -> str | None:
    """Name of the first loss term (in `total_loss` order: components before sums) that is nan or inf."""
    for name, value in terms.items():
        if not bool(torch.isfinite(torch.as_tensor(value)).all()):
            return name
    return None


def _log_record(step: int, lr: float, grad_norm: float, elapsed: float, terms: dict) -> dict:
    rec: dict[str, Any] = {"step": step, "lr": lr, "grad_norm": grad_norm, "elapsed_s": round(elapsed, 3)}
    rec.update({name: float(value) for name, value in terms.items()})
    return rec


def train(cfg: Config, out_dir: str | Path, data_dir: str | Path | GeneratedScenes = "data_tiny", resume: bool = False,
          stop_after: int | None = None, num_scenes: int | None = None, progress: bool = True,
          device: str | torch.device = "cpu", workers: int = 0) -> list[dict]:
    """Train (or resume) a run; returns the log records written by this call.

    Args:
        cfg: the full config (model, loss, train); on resume it must equal the stored one.
        out_dir: the run folder RUN_DIR.
        data_dir: a data folder with a ``train`` split (default ``data_tiny``), or `GeneratedScenes` (scenes
            simulated from their seeds as the steps draw them; ``--generate N``).
        resume: continue from ``RUN_DIR/last.pt``.
        stop_after: stop (with a checkpoint) after this many steps of this call -- an interruption, for tests
            and for splitting a long run; the schedule still runs to ``cfg.train.steps``.
        num_scenes: use only the first scenes of the split (overfitting checks).
        progress: show the tqdm bar.
        device: "cpu", "cuda", "mps", "auto" (`minidetra.devices.resolve_device`) or a torch.device; the precision
            is the config's (`TrainConfig.precision`).
        workers: DataLoader worker processes that build the batches (0: this process).
    Under ``torchrun`` every rank calls this with the same arguments and trains its share (`minidetra.distributed`);
    every rank uses rank 0's `cfg`, and only rank 0 touches RUN_DIR.
    Raises:
        TrainingError on a non-finite loss or gradient, or a run folder that does not fit the request (another
        training holds it, it holds a run and resume is off, or it has nothing to resume);
        TrainingInterrupted after SIGINT / SIGTERM, once the step under way is finished and saved;
        UsageError for a device this machine lacks, or a batch that the ranks cannot share evenly.
    """
    device = resolve_device(device) if isinstance(device, str) else device
    check_precision(cfg.train.precision, device)
    if workers < 0:
        raise UsageError("--workers must be >= 0")
    out = Path(out_dir)
    with process_group(device) as ranks:                            # one process: Ranks(), and nothing happens
        cfg = ranks.from_main(lambda: cfg)
        if cfg.train.batch_size % ranks.world:
            raise UsageError(f"--batch-size {cfg.train.batch_size} cannot be shared by {ranks.world} processes; "
                             f"use a multiple of {ranks.world}")
        if ranks.main:
            out.mkdir(parents=True, exist_ok=True)
        with _run_lock(out) if ranks.main else contextlib.nullcontext(), _stop_requests(ranks.world == 1) as stop:
            scenes = _training_scenes(cfg, data_dir, num_scenes)   # first: a bad --data leaves nothing behind
            run = _open_run(cfg, out, resume, ranks, scenes)
            return _train_loop(cfg, out, run, scenes, stop_after, progress and ranks.main, stop, workers)


class TrainingInterrupted(Interrupted, TrainingError):
    """SIGINT or SIGTERM stopped training between two steps; the steps done are saved in last.pt. An `Interrupted`
    (the command line prints the message as it is and exits 130) that is also a `TrainingError`."""


LOCK_NAME = ".lock"


@contextlib.contextmanager
def _run_lock(out: Path):
    """Hold RUN_DIR/.lock (the process id) while training, so that a second `train` into the same folder is
    refused instead of interleaving its log and checkpoints with ours. A lock whose process is gone (a crash,
    a killed run) is taken over."""
    lock = out / LOCK_NAME
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            break
        except FileExistsError:
            owner = lock.read_text().strip()
            if owner.isdigit() and int(owner) != os.getpid() and _process_alive(int(owner)):
                raise TrainingError(f"{out}: another training (process {owner}) is using this run folder; "
                                    f"wait for it or choose another --out") from None
            lock.unlink(missing_ok=True)                     # stale: its process is gone
    else:
        raise TrainingError(f"{lock}: cannot take the run folder's lock")
    with os.fdopen(fd, "w") as f:
        f.write(str(os.getpid()))
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:                                  # alive, but another user's
        return True
    return True


@contextlib.contextmanager
def _stop_requests(second_stops_at_once: bool = True):
    """SIGINT (Ctrl-C) and SIGTERM set a flag that the loop reads between steps, so an interruption never lands
    in the middle of a step (where dropout RNG, BatchNorm statistics and weights would belong to different
    steps). A second Ctrl-C stops at once -- except under torchrun (`second_stops_at_once` False), whose workers
    receive every Ctrl-C twice: from the terminal and forwarded by torchrun. Outside the main thread (no signal
    handlers there) nothing changes."""
    stop: dict[str, int | None] = {"signal": None}
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def request(signum, _frame):
        if stop["signal"] is not None and signum == signal.SIGINT and second_stops_at_once:
            raise KeyboardInterrupt
        stop["signal"] = signum

    previous = {sig: signal.signal(sig, request) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@dataclasses.dataclass
class _Run:
    """What `_open_run` sets up: the seeded (or restored) model, optimiser and schedule, and the step to start;
    `forward` is what the step calls (the model itself, or its DDP wrapper) and `ranks` where this process stands."""
    model: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: Any
    start: int
    forward: nn.Module
    ranks: Ranks


def _open_run(cfg: Config, out: Path, resume: bool, ranks: Ranks, scenes: SceneCache) -> _Run:
    """Check the run folder against the request (its config, then its training scenes), build the model (seeded:
    the same seed gives the same initial weights) on the device and restore it on resume; trim the log to the
    resumed step (a crash may have logged steps after the checkpoint). Only rank 0 reads and writes the folder;
    it hands the checkpoint to the others."""
    stored = ranks.from_main(lambda: _stored_run(cfg, out, resume))
    stored_data = ranks.from_main(lambda: _stored_data(out, scenes, resume))
    torch.manual_seed(cfg.train.seed)
    model, forward = data_parallel(DeTra(cfg.model).to(ranks.device), ranks)
    optimizer = build_optimizer(model, cfg.train)
    scheduler = cosine_schedule(optimizer, cfg.train.steps)
    start = 0
    if stored is not None:
        start = restore_training_state(out / LAST_NAME, stored, model, optimizer, scheduler)
    if ranks.main:
        if not resume:
            write_text_atomic(out / CONFIG_NAME, json.dumps(to_dict(cfg), indent=2))
        if stored_data is None:
            write_text_atomic(out / DATA_NAME, json.dumps(_data_record(scenes), indent=2) + "\n")
        log_path = out / LOG_NAME
        old = _read_log(log_path) if resume and log_path.exists() else []
        write_text_atomic(log_path, "".join(json.dumps(r) + "\n" for r in old if r["step"] <= start))
    return _Run(model, optimizer, scheduler, start, forward, ranks)


def _stored_run(cfg: Config, out: Path, resume: bool) -> dict | None:
    """The checkpoint to resume (read, and checked to hold a run of `cfg`), or None for a new run; a run folder that
    does not fit the request is a `TrainingError`."""
    last = out / LAST_NAME
    if resume and not last.is_file():
        raise TrainingError(f"{last}: nothing to resume (no last.pt in the run folder)")
    if not resume and last.exists():
        raise TrainingError(f"{out}: already holds a run ({LAST_NAME}); pass --resume or choose a new --out")
    if not resume:
        return None
    data = read_checkpoint(last)
    if data["config"] != cfg:
        raise TrainingError(f"{last}: the run was trained with another config; resume it with the same "
                            f"--config/--steps/--batch-size/--seed/--precision")
    return data


DATA_NAME = "data.json"


def _data_record(scenes: SceneCache) -> dict:
    """What a run was trained on: the data folder, and its train scenes by checksum (the folder may move)."""
    files = scenes.dataset.files[:len(scenes)]                # generated scenes: known by their seeds
    digest = hashlib.sha256("".join(f["sha256"] or f"seed {f['seed']};" for f in files).encode()).hexdigest()
    return {"folder": str(scenes.dataset.root), "train_scenes": len(files), "train_sha256": digest}


def _stored_data(out: Path, scenes: SceneCache, resume: bool) -> dict | None:
    """On resume, the run's data.json, checked to name these very training scenes (a resumed run on other
    scenes would go on silently with another dataset); None for a new run or a run from before data.json."""
    path = out / DATA_NAME
    if not resume or not path.is_file():
        return None
    try:
        stored = json.loads(path.read_text())
        same = {k: stored[k] for k in ("train_scenes", "train_sha256")}
    except (ValueError, KeyError, TypeError):
        raise TrainingError(f"{path}: not a record of the run's data; restore it or start a new run") from None
    if same != {k: v for k, v in _data_record(scenes).items() if k != "folder"}:
        raise TrainingError(f"{path}: the run was trained on other scenes ({stored.get('folder')}, "
                            f"{stored['train_scenes']} train scenes); resume it with --data {stored.get('folder')}")
    return stored


def _read_log(path: Path) -> list[dict]:
    """The records of a run's log. A last line cut short (a crash or a full disk while appending) is dropped: its
    step came after the last checkpoint, which is written only after the step's record."""
    lines = path.read_text().splitlines()
    records = []
    for number, line in enumerate(lines, 1):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if number < len(lines):
                raise TrainingError(f"{path}: line {number} is not a JSON record; the log is damaged") from None
    return records


def _training_scenes(cfg: Config, data_dir: str | Path | GeneratedScenes, num_scenes: int | None) -> SceneCache:
    """The train split (of a data folder, or `GeneratedScenes`) as a `SceneCache`, with the config's
    augmentation. A folder's scenes are all loaded now; generated ones are simulated when a step draws them."""
    tc = cfg.train
    generated = isinstance(data_dir, GeneratedScenes)
    dataset = data_dir if generated else SceneDataset(data_dir, "train")
    mismatch = waypoint_mismatch(cfg.model, dataset.world)
    if mismatch:
        raise DataError(Path(str(data_dir)) / MANIFEST_NAME, mismatch)
    augment = None
    if tc.augment_rotate or tc.augment_reflect:
        augment = SceneAugment.for_training(dataset.world, tc)
    scenes = SceneCache(dataset, LaneGraphTransform(cfg.model.map), num_scenes, augment, tc.seed)
    if len(scenes) == 0:
        raise TrainingError(f"{data_dir}: the train split holds no scenes")
    if not generated:
        scenes.load_all()
    return scenes


def _train_step(cfg: Config, run: _Run, batch: dict, step: int, last: Path) -> tuple[float, float, dict]:
    """One optimisation step; returns (learning rate used, gradient norm, loss terms). Stops on non-finite values
    before the weights change."""
    run.forward.train()
    with autocast_forward(run.model, run.ranks.device, cfg.train.precision):   # fp32: nothing at all
        outputs = run.forward(batch)                                         # the model, or its DDP wrapper
    # the loss in fp32 and outside autocast (minidetra.devices), of the whole global batch (minidetra.distributed;
    # in one process: these very outputs and this batch)
    loss, terms = total_loss(*run.ranks.whole_batch(as_fp32(outputs), batch), cfg)
    bad = first_non_finite(terms)
    if bad is not None:
        raise TrainingError(f"step {step + 1}: loss term '{bad}' is {float(terms[bad])}; stopping "
                            f"(last checkpoint: {last if last.exists() else 'none'})")
    run.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = float(nn.utils.clip_grad_norm_(run.model.parameters(), cfg.train.grad_clip))
    if not math.isfinite(grad_norm):
        raise TrainingError(f"step {step + 1}: gradient norm is {grad_norm} (loss {float(terms['total']):.4g}); "
                            f"stopping (last checkpoint: {last if last.exists() else 'none'})")
    lr = run.optimizer.param_groups[0]["lr"]
    run.optimizer.step()
    run.scheduler.step()
    return lr, grad_norm, terms


def _batches(cfg: Config, scenes: SceneCache, ranks: Ranks, start: int, end: int, workers: int) -> Iterator[dict]:
    """This rank's share of the batches of steps start .. end - 1, in order: built in this process when `workers` is
    0, else by that many DataLoader worker processes (the same batches: each is a pure function of its step)."""
    batches = StepBatches(scenes, cfg.train, ranks)
    if workers == 0:
        return (batches[step] for step in range(start, end))
    # generator: the loader draws its workers' seeds from its own generator, not from torch's, which dropout reads
    loader = torch.utils.data.DataLoader(batches, batch_size=None, sampler=range(start, end), num_workers=workers,
                                         collate_fn=_as_is, worker_init_fn=_ignore_interrupts,
                                         pin_memory=ranks.device.type == "cuda",
                                         generator=torch.Generator().manual_seed(cfg.train.seed))
    return iter(loader)


def _as_is(batch: dict) -> dict:
    """The DataLoader's collate: the item already is a collated batch."""
    return batch


def _ignore_interrupts(_worker: int) -> None:
    """Ctrl-C reaches every process of the terminal; the workers leave it to the main process, which stops between
    two steps (`_stop_requests`) and then ends them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _reseed_dropout(cfg: Config, ranks: Ranks, step: int) -> None:
    """Outside the default run (one process on the CPU), seed torch's generator -- which dropout draws from -- with
    (seed, step, rank) before every step (module docstring). The default run keeps its one checkpointed generator."""
    if ranks.world > 1 or ranks.device.type != "cpu":
        torch.manual_seed(((cfg.train.seed * 1_000_003 + step) * 4_099 + ranks.rank) % 2 ** 63)


def _append_record(log, record: dict, path: Path, stopped: Callable[[], str]) -> None:
    """Append one JSON line to the unbuffered log; a full disk is a `TrainingError` naming the file and saying
    what is kept (`stopped()`)."""
    try:
        data = (json.dumps(record) + "\n").encode()
        while data:
            data = data[log.write(data):]
    except OSError as err:
        raise TrainingError(f"{path}: cannot append to it ({failure_reason(err)}); {stopped()}") from None


def _train_loop(cfg: Config, out: Path, run: _Run, scenes: SceneCache, stop_after: int | None, progress: bool,
                stop: dict, workers: int = 0) -> list[dict]:
    """Steps run.start .. end: log every `log_every`, checkpoint every `ckpt_every` and at the end; a stop request
    (`_stop_requests`, on any rank) is honoured between steps: save, then raise `TrainingInterrupted`. Only rank 0
    writes the log and the checkpoints."""
    from tqdm import tqdm

    tc = cfg.train
    last = out / LAST_NAME
    end = tc.steps if stop_after is None else min(tc.steps, run.start + stop_after)
    ranks = run.ranks
    batches = _batches(cfg, scenes, ranks, run.start, end, workers)
    stopping = False
    records: list[dict] = []
    running = None
    t0 = time.perf_counter()
    done = run.start   # steps whose update is applied
    saved = run.start if last.is_file() else None   # the step last.pt holds

    def stopped() -> str:
        holds = f"{last} holds step {saved}" if saved is not None else "no checkpoint was saved"
        return f"training stopped after step {done} ({holds})"

    def save(path: Path) -> None:
        """Checkpoint the steps done; a failed write (full disk) stops training, saying what last.pt holds."""
        nonlocal saved
        if not ranks.main:
            return
        try:
            save_checkpoint(path, run.model, cfg, done, run.optimizer, run.scheduler)
        except WriteError as err:
            raise TrainingError(f"{err}; {stopped()}") from None
        if path == last:
            saved = done

    # the log unbuffered: a record is on disk once written, and a failed append raises once, here, not again
    # when the file is closed. Ranks other than 0 append to os.devnull.
    with tqdm(total=tc.steps, initial=run.start, desc="train", unit="step", disable=not progress,
              dynamic_ncols=True) as bar, (out / LOG_NAME if ranks.main else Path(os.devnull)).open(
                  "ab", buffering=0) as log:
        for step in range(run.start, end):
            stopping = ranks.any(stop["signal"] is not None)
            if stopping:
                break
            _reseed_dropout(cfg, ranks, step)
            batch = to_device(next(batches), ranks.device)
            lr, grad_norm, terms = _train_step(cfg, run, batch, step, last)
            done = step + 1
            running = float(terms["total"]) if running is None else 0.9 * running + 0.1 * float(terms["total"])
            bar.update()
            bar.set_postfix(loss=f"{running:.3f}")
            if done % tc.log_every == 0 or done == end or stop["signal"] is not None:
                records.append(_log_record(done, lr, grad_norm, time.perf_counter() - t0, terms))
                _append_record(log, records[-1], out / LOG_NAME, stopped)
            if done % tc.ckpt_every == 0:
                save(out / f"ckpt_{done:06d}.pt")
                save(last)
    if (done > run.start and done % tc.ckpt_every != 0) or saved is None:
        save(last)          # (saved is None: a stop before the first step of a new run; last.pt then holds step 0)
    if (stopping or stop["signal"] is not None) and done < end:
        why = signal.Signals(stop["signal"]).name if stop["signal"] is not None else "stopped on another rank"
        raise TrainingInterrupted(f"interrupted at step {done} of {tc.steps} ({why}); "
                                  f"{last} holds it: resume with --resume")
    return records


# ------------------------------------------------------------------------------------------------------------
# command line (registered in minidetra.cli)
# ------------------------------------------------------------------------------------------------------------
def config_from_args(args: argparse.Namespace) -> Config:
    """The preset named by --config with the --steps / --batch-size / --seed / --precision overrides applied."""
    cfg = get_config(args.config)
    changes = {k: v for k, v in _train_overrides(args) if v is not None}
    for name, value in changes.items():
        if name == "precision":
            continue
        if value < (0 if name == "seed" else 1):
            raise UsageError(f"--{name.replace('_', '-')} must be {'>= 0' if name == 'seed' else '>= 1'}")
    if changes.get("seed", 0) > MAX_SEED:
        raise UsageError(f"--seed must be <= {MAX_SEED} (2**32 - 1)")
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **changes)) if changes else cfg


def _train_overrides(args: argparse.Namespace) -> tuple[tuple[str, Any], ...]:
    """(TrainConfig field, command-line value or None) of the options that change the config."""
    return (("steps", args.steps), ("batch_size", args.batch_size), ("seed", args.seed),
            ("precision", getattr(args, "precision", None)))


def run_train(args: argparse.Namespace) -> int:
    """`python -m minidetra train`: exit 0 when done. Ctrl-C / SIGTERM raise `TrainingInterrupted` (the steps done
    are saved) and every other problem a `MinidetraError`; `minidetra.cli.main` turns them into one line on stderr
    and exit status 130 or 1."""
    cfg = config_from_args(args)
    if args.resume and (Path(args.out) / LAST_NAME).is_file():
        stored = read_checkpoint(Path(args.out) / LAST_NAME)["config"]
        if stored.model.name != cfg.model.name:
            raise TrainingError(f"{Path(args.out) / LAST_NAME}: was trained with --config {stored.model.name}, "
                                f"not {cfg.model.name}")
        # flags left out on resume mean "as stored"
        cfg = dataclasses.replace(stored, train=dataclasses.replace(
            stored.train, **{k: getattr(cfg.train, k) for k, v in _train_overrides(args) if v is not None}))
    try:
        records = train(cfg, args.out, _training_data(args), resume=args.resume, device=args.device,
                        workers=args.workers)
    except MinidetraError as err:
        if rank_from_environment() != 0:                    # every rank stops; rank 0 alone says why
            return err.exit_code if isinstance(err, Interrupted) else 1
        raise
    if rank_from_environment() == 0:
        final = f"; last loss {records[-1]['total']:.4f}" if records else ""
        print(f"trained {cfg.model.name} to step {cfg.train.steps} in {args.out}{final}")
    return 0


def _training_data(args: argparse.Namespace) -> Path | GeneratedScenes:
    """--data, or with --generate the scenes simulated from their seeds."""
    if args.generate is None:
        return args.data if args.data is not None else Path("data_tiny")
    if args.data is not None:
        raise UsageError("--generate replaces --data: give one of them")
    if args.generate < 1 or args.generate_seed < 0:
        raise UsageError("--generate must be >= 1 and --generate-seed >= 0")
    return GeneratedScenes(args.generate, args.generate_seed)


def add_train_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train DeTra on a data folder",
                       description="Train the model end to end: AdamW, cosine decay, gradient clipping; logs every "
                                   "loss term to RUN_DIR/log.jsonl, checkpoints to RUN_DIR/*.pt.")
    p.add_argument("--config", required=True, choices=sorted(PRESETS), help="model/training preset")
    p.add_argument("--out", required=True, type=Path, help="run folder RUN_DIR")
    p.add_argument("--data", type=Path, default=None, help="data folder (default data_tiny)")
    p.add_argument("--generate", type=int, default=None, metavar="N",
                   help="instead of --data: N training scenes simulated from their seeds as the steps draw them "
                        "(the scenes `generate-data --split train --scenes N --seed S` would write)")
    p.add_argument("--generate-seed", type=int, default=0, metavar="S", help="base seed of --generate (default 0)")
    p.add_argument("--steps", type=int, default=None, help="optimisation steps (default: the preset's)")
    p.add_argument("--batch-size", type=int, default=None, help="scenes per batch (default: the preset's)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: the preset's)")
    p.add_argument("--resume", action="store_true", help="continue RUN_DIR/last.pt exactly where it stopped")
    add_device_options(p, precision_default=None)
    p.add_argument("--workers", type=int, default=0,
                   help="DataLoader processes that build the batches (default 0: this process)")
    p.set_defaults(func=run_train)

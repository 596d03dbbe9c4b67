"""Devices and precision (minidetra/devices.py): a device the machine lacks is one line; bf16 trains and keeps boxes,
losses and metrics in fp32; no tensor is made on an unnamed device; checkpoints written on a GPU load here."""
from __future__ import annotations

import importlib
import traceback
from pathlib import Path

import pytest
import torch
from torch.overrides import TorchFunctionMode

import minidetra.evaluate as evaluate_mod
import minidetra.losses.detection as detection_mod
import minidetra.losses.forecasting as forecasting_mod
import minidetra.losses.matcher as matcher_mod
import minidetra.model.header as header_mod
from minidetra.checkpoint import load_model, read_checkpoint, save_checkpoint
from minidetra.cli import main
from minidetra.config import tiny
from minidetra.data.dataset import SceneDataset, collate_scenes
from minidetra.devices import as_fp32, resolve_device
from minidetra.errors import UsageError
from minidetra.losses import total_loss
from minidetra.map.lane_graph import LaneGraphTransform
from minidetra.model.detra import DeTra
from minidetra.train import train
from test_train import DATA, small_config

init_loss_mod = importlib.import_module("minidetra.losses.init_loss")   # the package's `init_loss` is a function
SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "tiny" / "model.pt"
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")


@no_cuda
@pytest.mark.parametrize("argv", [
    ["train", "--config", "tiny", "--out", "{tmp}/run", "--device", "cuda"],
    ["evaluate", "--checkpoint", str(SHIPPED), "--device", "cuda", "--json", "{tmp}/eval.json"],
    ["bench", "train", "--steps", "1", "--device", "cuda"],
    ["ablate", "--out", "{tmp}/ablate", "--steps", "1", "--device", "cuda"],
])
def test_cuda_without_cuda_is_one_line_and_touches_nothing(argv, tmp_path, capsys):
    assert main([a.format(tmp=tmp_path) for a in argv]) == 1
    captured = capsys.readouterr()
    assert captured.err.startswith("error: --device cuda: this machine has no CUDA device") and \
        captured.err.count("\n") == 1, captured.err
    assert captured.out == "" and list(tmp_path.iterdir()) == []


def test_device_names():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else
                                           "mps" if torch.backends.mps.is_available() else "cpu")
    with pytest.raises(UsageError, match="--device must be one of"):
        resolve_device("tpu")


class _Spy:
    """Wraps functions at their use sites and records, per name, the dtypes of their floating tensor arguments and
    results and whether CPU autocast was on."""

    def __init__(self, monkeypatch) -> None:
        self.seen: dict[str, set] = {}
        self.monkeypatch = monkeypatch

    def watch(self, module, name: str, label: str) -> None:
        real = getattr(module, name)

        def spy(*args, **kwargs):
            out = real(*args, **kwargs)
            self.seen.setdefault(label, set()).update(
                (str(t.dtype), torch.is_autocast_enabled("cpu")) for t in _floats([args, kwargs, out]))
            return out

        self.monkeypatch.setattr(module, name, spy)


def _floats(tree):
    """The floating tensors in nested dicts, lists and tuples."""
    if torch.is_tensor(tree):
        if tree.is_floating_point():
            yield tree
    elif isinstance(tree, dict):
        for value in tree.values():
            yield from _floats(value)
    elif isinstance(tree, (list, tuple)):
        for value in tree:
            yield from _floats(value)


def test_bf16_trains_and_boxes_losses_and_metrics_stay_fp32(tmp_path, monkeypatch):
    spy = _Spy(monkeypatch)
    spy.watch(header_mod, "rotated_nms", "nms")                       # inside the forward pass, under autocast
    spy.watch(init_loss_mod, "rotated_iou", "init IoU")
    spy.watch(matcher_mod, "pairwise_rotated_giou", "matching gIoU")
    spy.watch(matcher_mod.HungarianMatcher, "cost_matrix", "matching cost")
    spy.watch(detection_mod, "rotated_giou", "gIoU loss")
    spy.watch(forecasting_mod, "laplace_nll", "Laplacian NLL")
    spy.watch(forecasting_mod, "rotated_iou", "true-positive IoU")
    spy.watch(evaluate_mod, "predictions_from_output", "metrics")
    layers: set = set()                                 # what the convolutions and linear layers compute in
    hook = torch.nn.modules.module.register_module_forward_hook(
        lambda m, _i, out: layers.add(str(out.dtype)) if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear)) else None)
    try:
        cfg = small_config(steps=30, augment_rotate=False, precision="bf16")   # two fixed scenes, learnt by heart
        total = [r["total"] for r in train(cfg, tmp_path / "run", DATA, num_scenes=2, progress=False)]
        predictions, _ = evaluate_mod.predict_split(load_model(tmp_path / "run" / "last.pt")[0],
                                                    _Scenes(SceneDataset(DATA, "val"), cfg, 2), precision="bf16")
    finally:
        hook.remove()
    print(f"\nbf16 training: loss {total[0]:.3f} at step 1, peak {max(total[:3]):.3f}, "
          f"{sum(total[-3:]) / 3:.3f} over the last 3 of {len(total)} steps")
    assert sum(total[-3:]) / 3 < min(total[0], 0.5 * max(total[:3]))
    assert "torch.bfloat16" in layers                                      # autocast did compute in bf16
    for label in ("init IoU", "matching gIoU", "matching cost", "gIoU loss", "Laplacian NLL", "true-positive IoU",
                  "metrics"):
        assert spy.seen[label] == {("torch.float32", False)}, (label, spy.seen[label])   # fp32, autocast off
    assert {dtype for dtype, _ in spy.seen["nms"]} == {"torch.float32"} and (
        "torch.float32", True) in spy.seen["nms"]                          # fp32 boxes inside the autocast forward
    assert read_checkpoint(tmp_path / "run" / "last.pt")["config"].train.precision == "bf16"
    assert all(p["boxes"].dtype.name == "float32" for p in predictions[-1])


class _Scenes:
    """The first `n` scenes of a dataset with their lane graphs (a small split for `predict_split`)."""

    def __init__(self, dataset: SceneDataset, cfg, n: int) -> None:
        self.dataset, self.graph, self.n = dataset, LaneGraphTransform(cfg.model.map), n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        return self.graph(self.dataset[i])


def test_as_fp32_leaves_fp32_tensors_as_they_are():
    """The default path stays bit-identical: in fp32, as_fp32 hands back the very tensors."""
    x, mask = torch.randn(3), torch.ones(3, dtype=torch.bool)
    out = as_fp32({"a": [x, None], "m": mask, "b": x.bfloat16()})
    assert out["a"][0] is x and out["a"][1] is None and out["m"] is mask and out["b"].dtype == torch.float32


_FACTORIES = {torch.zeros, torch.ones, torch.full, torch.empty, torch.arange, torch.tensor, torch.as_tensor,
              torch.linspace, torch.eye, torch.rand, torch.randn, torch.randint, torch.randperm, torch.from_numpy}


class _UnnamedDevices(TorchFunctionMode):
    """Records every tensor of one or more dimensions that a factory (torch.zeros, torch.arange, ...) makes without
    `device=`: on a GPU it would be a CPU tensor in the middle of the step (0-dim tensors may mix with any device)."""

    def __init__(self) -> None:
        super().__init__()
        self.found: list[str] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        if func in _FACTORIES and "device" not in kwargs and torch.is_tensor(out) and out.dim() > 0:
            frames = [f for f in traceback.extract_stack() if "/minidetra/" in f.filename] or [None]
            where = f"{frames[-1].filename.split('/minidetra/')[-1]}:{frames[-1].lineno}" if frames[-1] else "?"
            self.found.append(f"torch.{func.__name__} at {where}")
        return out


def test_the_step_makes_no_tensor_on_an_unnamed_device():
    """A CPU-only proxy for "every tensor lands on the right device": the forward pass, the loss and the backward
    pass name the device of every tensor they make (the batch, built by the data path on the CPU, is moved once)."""
    cfg = small_config(steps=1)
    dataset = SceneDataset(DATA, "train", transform=LaneGraphTransform(cfg.model.map))
    batch = collate_scenes([dataset[0], dataset[1]])
    torch.manual_seed(0)
    model = DeTra(cfg.model).train()
    with _UnnamedDevices() as audit:
        torch.zeros(2)                                                     # the audit sees a planted one
        loss, _ = total_loss(model(batch), batch, cfg)
        loss.backward()
    assert audit.found[0].startswith("torch.zeros") and audit.found[1:] == [], audit.found


def test_a_checkpoint_written_on_a_gpu_loads_on_this_machine(tmp_path, monkeypatch):
    """A file whose tensors say cuda:0 (as one written on a GPU does) loads, thanks to map_location="cpu"."""
    import torch.serialization

    cfg = tiny()
    torch.manual_seed(0)
    model = DeTra(cfg.model)
    monkeypatch.setattr(torch.serialization, "location_tag", lambda storage: "cuda:0")
    save_checkpoint(tmp_path / "gpu.pt", model, cfg, step=7)
    monkeypatch.undo()
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="CUDA"):                  # what map_location saves us from
            torch.load(tmp_path / "gpu.pt", weights_only=True)
    loaded, _, data = load_model(tmp_path / "gpu.pt", device="cpu")
    assert data["step"] == 7 and all(p.device.type == "cpu" for p in loaded.parameters())
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value)

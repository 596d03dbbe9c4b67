"""Checkpoints: the weights, the exact config that built them, and everything needed to resume training.

A checkpoint is one `torch.save` file holding plain data only (tensors, dicts, lists, numbers, strings), so it
is read back with `torch.load(..., weights_only=True)`: loading a file never runs code from it.

Contents (a dict):

* ``format_version`` -- `CHECKPOINT_FORMAT`; a file written by another version is refused.
* ``config`` -- the full `minidetra.config.Config` as a dict (`to_dict`); the model is rebuilt from it, so a
  checkpoint is self-describing (`load_model` needs no preset name).
* ``model`` -- the model's `state_dict()` (weights and BatchNorm statistics).
* ``step`` -- optimisation steps done so far.
* ``optimizer``, ``scheduler`` -- their `state_dict()`s, or None for a weights-only checkpoint.
* ``rng`` -- ``{"torch": torch.get_rng_state()}``: the global torch generator that dropout draws from, so that a
  resumed run continues with exactly the random numbers the uninterrupted run would have drawn.

Every problem is reported as a `CheckpointError` with one line naming the file and what is wrong: the file is
missing, corrupt or not a minidetra checkpoint (another kind of file, or one holding Python objects other than
plain data: refused unread), it has another format version, an entry of the wrong kind (``model`` not a dict of
tensors, weights that are NaN, a negative ``step``, an ``rng`` that is not a generator state), or its config does
not match its weights (missing or unexpected parameters, or a parameter of another shape). A checkpoint that
cannot be written (a full disk) is a `minidetra.atomic.WriteError`; the previous file of that name is kept.
"""
from __future__ import annotations

import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

from minidetra.atomic import atomic_write
from minidetra.config import Config, from_dict, to_dict
from minidetra.errors import MinidetraError

CHECKPOINT_FORMAT = 1
_REQUIRED_KEYS = ("format_version", "config", "model", "step")


class CheckpointError(MinidetraError, RuntimeError):
    """A checkpoint that cannot be used; the message is one line naming the file and the problem. (Also a
    `RuntimeError`, what it derived from before the `MinidetraError` base.)"""


def save_checkpoint(path: str | os.PathLike, model: nn.Module, cfg: Config, step: int,
                    optimizer: torch.optim.Optimizer | None = None,
                    scheduler: Any | None = None) -> None:
    """Write a checkpoint to `path` (atomically, `minidetra.atomic.atomic_write`: a half-written file never
    replaces a good one; a failed write raises `WriteError` naming the file and leaves no temporary file).

    Args:
        path: destination file (parent folders are created).
        model: the model whose `state_dict()` is stored.
        cfg: the full config the model was built from.
        step: optimisation steps done.
        optimizer, scheduler: stored when given, for `--resume`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format_version": CHECKPOINT_FORMAT,
        "config": to_dict(cfg),
        "model": model.state_dict(),
        "step": int(step),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "rng": {"torch": torch.get_rng_state()},
    }
    # torch.save into our file object, not a file name: then a full disk surfaces as Python's OSError (inside
    # torch's RuntimeError) with the system's reason, which `WriteError` reports
    with atomic_write(path, failures=(RuntimeError,)) as f:
        torch.save(payload, f)


def read_checkpoint(path: str | os.PathLike) -> dict:
    """Read and validate a checkpoint file; returns its dict with ``config`` parsed into a `Config`.

    Raises:
        CheckpointError: missing or unreadable file, not a minidetra checkpoint, wrong format version, missing
            or malformed entries, or a stored config this version of minidetra does not understand.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if not zipfile.is_zipfile(path):           # torch.save has written zip archives since torch 1.6
        raise CheckpointError(f"{path}: not a minidetra checkpoint (not a zip archive: another kind of file, "
                              f"or a corrupt or truncated one)")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:             # torch's advice (weights_only=False) would run the file's code
        raise CheckpointError(f"{path}: not a minidetra checkpoint (it holds Python objects other than tensors "
                              f"and plain data; refused without running them)") from None
    except Exception as err:  # torch raises many kinds (zip, EOF, RuntimeError) for a damaged file
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(err).__name__}: {_first_line(err)})") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: not a minidetra checkpoint (holds a {type(data).__name__}, not a dict)")
    missing = [k for k in _REQUIRED_KEYS if k not in data]
    if missing:
        raise CheckpointError(f"{path}: not a minidetra checkpoint (missing entries {missing})")
    if type(data["format_version"]) is not int or data["format_version"] != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: checkpoint format version {data['format_version']!r}, "
                              f"this minidetra reads version {CHECKPOINT_FORMAT}")
    _check_entries(path, data)
    try:
        data["config"] = from_dict(Config, data["config"])
    except (ValueError, TypeError) as err:
        raise CheckpointError(f"{path}: stored config does not fit this minidetra ({err})") from None
    return data


def _first_line(err: BaseException) -> str:
    """The first sentence of an exception's message, without torch's "[enforce fail at file.cc:N] . " prefix."""
    line = (str(err).strip().splitlines() or [""])[0]
    if line.startswith("[enforce fail at"):
        line = line.partition("]")[2].lstrip(" .")
    return line.split(". ")[0]


def _check_entries(path: Path, data: dict) -> None:
    """The kinds of the entries (module docstring): a bad one is a one-line `CheckpointError`, not a traceback
    later (an int as ``model``), a silent skip (an ``rng`` string) or a nonsense resume (``step`` -5)."""
    def need(cond: bool, problem: str) -> None:
        if not cond:
            raise CheckpointError(f"{path}: not a minidetra checkpoint ({problem})")

    need(isinstance(data["config"], dict), f"'config' is {_describe(data['config'])}, not a dict")
    state = data["model"]
    need(isinstance(state, dict) and all(isinstance(k, str) and torch.is_tensor(v) for k, v in state.items()),
         f"'model' is {_describe(state)}, not a dict of named tensors")
    need(type(data["step"]) is int and data["step"] >= 0, f"'step' is {_describe(data['step'])}, not a count >= 0")
    for key in ("optimizer", "scheduler"):
        need(data.get(key) is None or isinstance(data[key], dict),
             f"'{key}' is {_describe(data.get(key))}, not a dict or None")
    rng = data.get("rng")
    need(rng is None or (isinstance(rng, dict) and isinstance(rng.get("torch"), torch.Tensor)
                         and rng["torch"].dtype == torch.uint8 and rng["torch"].dim() == 1),
         f"'rng' is {_describe(rng)}, not {{'torch': a generator state (uint8 tensor)}}")
    bad = next((k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())), None)
    if bad is not None:
        raise CheckpointError(f"{path}: weights hold NaN or infinite values (e.g. {bad!r}); not usable")


def _describe(value: Any) -> str:
    """A short plain value as itself (-5, 'abc'), anything else by its type."""
    if isinstance(value, (bool, int, float, str)) and len(repr(value)) <= 40:
        return repr(value)
    return "None" if value is None else f"a {type(value).__name__}"


def check_weights_match(path: str | os.PathLike, model: nn.Module, state: dict[str, torch.Tensor]) -> None:
    """Raise a one-line `CheckpointError` unless `state` has exactly the keys and shapes of `model`'s weights."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong_shape = [k for k in expected if k in state and tuple(state[k].shape) != tuple(expected[k].shape)]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing (e.g. {missing[0]!r})")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]!r})")
    if wrong_shape:
        k = wrong_shape[0]
        problems.append(f"{len(wrong_shape)} of another shape (e.g. {k!r}: stored {tuple(state[k].shape)}, "
                        f"config gives {tuple(expected[k].shape)})")
    if problems:
        raise CheckpointError(f"{path}: config does not match the weights: " + "; ".join(problems) + " parameters")


def load_model(path: str | os.PathLike, device: str | torch.device | None = None) -> tuple[nn.Module, Config, dict]:
    """Rebuild the `DeTra` model a checkpoint describes and load its weights, on `device` (default: the CPU).

    A checkpoint loads on any machine, whatever device trained it: `read_checkpoint` maps every tensor to the CPU
    (``map_location="cpu"``: a file written on a GPU holds CUDA tensors, which a machine without CUDA cannot make),
    and the model is moved to `device` afterwards.

    Returns:
        (model in eval mode, its Config, the raw checkpoint dict (step, optimizer state, ...)).
    """
    from minidetra.model.detra import DeTra  # local import: the model package imports heavy pieces

    data = read_checkpoint(path)
    cfg: Config = data["config"]
    try:
        model = DeTra(cfg.model)
    except Exception as err:
        raise CheckpointError(f"{path}: stored config does not build a model ({type(err).__name__}: {err})") from None
    check_weights_match(path, model, data["model"])
    model.load_state_dict(data["model"])
    if device is not None:
        model.to(device)
    model.eval()
    return model, cfg, data


def restore_training_state(path: str | os.PathLike, data: dict, model: nn.Module,
                           optimizer: torch.optim.Optimizer, scheduler: Any) -> int:
    """Load weights, optimizer, scheduler and RNG state from a checkpoint dict read by `read_checkpoint`.

    Returns:
        The step to continue from.
    """
    check_weights_match(path, model, data["model"])
    if data.get("optimizer") is None or data.get("scheduler") is None:
        raise CheckpointError(f"{path}: weights-only checkpoint (no optimizer/scheduler state), cannot resume")
    model.load_state_dict(data["model"])
    try:
        optimizer.load_state_dict(data["optimizer"])
        scheduler.load_state_dict(data["scheduler"])
    except (ValueError, KeyError, RuntimeError, TypeError) as err:
        raise CheckpointError(f"{path}: optimizer state does not fit the model ({_first_line(err)})") from None
    if data.get("rng") is not None:                 # validated by read_checkpoint
        try:
            torch.set_rng_state(data["rng"]["torch"])
        except RuntimeError as err:
            raise CheckpointError(f"{path}: 'rng' is not a torch generator state ({_first_line(err)})") from None
    return int(data["step"])


def export_weights(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Write a weights-only copy of checkpoint `src` to `dst`: weights, full config, format version and step;
    no optimizer / scheduler state (a shipped model a third of the size; it loads with `load_model`, but
    `--resume` refuses it)."""
    model, cfg, data = load_model(src)
    save_checkpoint(dst, model, cfg, data["step"])

"""Tests of the benchmark tooling, not of any speed: the one timer (`benchmarks/timing.py`) and the argument
interface of `python -m minidetra bench` (each suite gets the options it reads; nothing here times anything
seriously -- the suites' own functions are replaced by recorders)."""
from __future__ import annotations

import time
from pathlib import Path

import pytest
import torch

from minidetra import cli
from minidetra.benchmarks import attention, lidar, train
from minidetra.benchmarks import map as map_bench
from minidetra.benchmarks.timing import time_call


def test_time_call_times_at_its_thread_count_after_a_warm_up_and_restores_the_count():
    before = torch.get_num_threads()
    seen = []

    def call() -> None:
        seen.append(torch.get_num_threads())
        time.sleep(0.02)

    timing = time_call(call, runs=3, threads=1 if before > 1 else 2, min_run_time=0.0)
    assert set(seen) == {timing.threads} and timing.threads != before
    assert torch.get_num_threads() == before
    assert timing.runs >= 3 and len(seen) > timing.runs                   # the warm-up call is not counted
    assert 0.02 <= timing.min <= timing.median < 1.0


def test_min_time_ms_keeps_the_notebooks_interface():
    """Notebooks 05 and 06 call `min_time_ms(fn, repeats)` (positionally and by keyword) and read milliseconds."""
    assert 10.0 <= attention.min_time_ms(lambda: time.sleep(0.01), 1) < 1000.0
    assert 10.0 <= attention.min_time_ms(lambda: time.sleep(0.01), repeats=2) < 1000.0


def test_bench_train_keeps_its_options(monkeypatch, tmp_path, capsys):
    calls = {}
    monkeypatch.setattr(train, "bench_train", lambda *a: calls.setdefault("bench_train", a) and {})
    monkeypatch.setattr(train, "print_report", lambda result: None)
    monkeypatch.setattr(train, "compare", lambda *a: calls.setdefault("compare", a) and {})
    monkeypatch.setattr(train, "print_compare", lambda *a: None)
    ckpt = tmp_path / "tiny.pt"
    assert cli.main(["bench", "train", "--steps", "1", "--checkpoint", str(ckpt), "--compare", "HEAD~1",
                     "--data", str(tmp_path)]) == 0
    assert calls["bench_train"] == (tmp_path, 2, 1, ckpt)                 # data, threads, steps, checkpoint
    assert calls["compare"] == ("HEAD~1", tmp_path, 2, 1)                  # rev, data, threads, steps
    assert cli.main(["bench", "--steps", "1", "train"]) == 0               # options may come first
    queries = {}
    monkeypatch.setattr(train, "bench_train", lambda *a, **kw: queries.setdefault("bench_train", kw) and {})
    monkeypatch.setattr(train, "compare", lambda *a, **kw: queries.setdefault("compare", kw) and {})
    assert cli.main(["bench", "train", "--steps", "1", "--queries", "32", "--compare", "HEAD~1"]) == 0
    assert queries == {"bench_train": {"num_queries": 32}, "compare": {"num_queries": 32}}   # the same model in both
    assert "=== train" in capsys.readouterr().out


def test_encoders_run_both_presets_with_their_own_defaults(monkeypatch):
    runs = []
    monkeypatch.setattr(lidar, "bench_lidar_encoder",
                        lambda preset, **kw: runs.append(("lidar", preset, kw["backward"], kw["repeats"])) or {})
    monkeypatch.setattr(lidar, "print_report", lambda r: None)
    monkeypatch.setattr(map_bench, "bench_map_encoder",
                        lambda preset, batch, data, repeats: runs.append(("map", preset, batch, repeats)) or {})
    monkeypatch.setattr(map_bench, "print_report", lambda r: None)
    assert cli.main(["bench", "encoders"]) == 0
    assert runs == [("lidar", "tiny", True, 5), ("lidar", "paper", False, 1), ("map", "tiny", 4, 5),
                    ("map", "paper", 1, 5)]
    runs.clear()
    assert cli.main(["bench", "encoders", "--preset", "tiny", "--repeats", "1", "--no-backward"]) == 0
    assert runs == [("lidar", "tiny", False, 1), ("map", "tiny", 4, 1)]


@pytest.mark.parametrize("argv, message", [
    (["model", "--steps", "1"], "--steps: read by none of the chosen suites (model)"),
    (["train", "--no-memory", "--scenes", "2"], "--no-memory, --scenes: read by none of the chosen suites (train)"),
    (["nonsense"], "unknown suite(s) nonsense"),
])
def test_options_no_chosen_suite_reads_are_one_line_errors(argv, message, capsys):
    assert cli.main(["bench", *argv]) == 1
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_scaling_lists_every_cell_and_says_why_one_cannot_run(monkeypatch, capsys):
    """`bench scaling`: a row per (device present, precision, processes); a cell this machine cannot run carries
    the reason instead of a figure (checked with a stand-in for the timed training)."""
    import minidetra.benchmarks.scaling as scaling

    monkeypatch.setattr(scaling, "devices_present", lambda: ["cpu", "cuda"])
    monkeypatch.setattr(scaling, "throughput", lambda device, precision, processes, *rest: 1.0 + processes)
    monkeypatch.setattr(scaling.torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(scaling.torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(scaling.torch.cuda, "is_bf16_supported", lambda: True)
    rows = scaling.bench_scaling("data_tiny", steps=1)
    cells = [(r["device"], r["precision"], r["processes"]) for r in rows]
    assert cells == [(d, p, n) for d in ("cpu", "cuda") for p in ("fp32", "bf16") for n in (1, 2)]
    assert [r["scenes_per_s"] for r in rows if r["device"] == "cpu"] == [2.0, 3.0, 2.0, 3.0]
    two_gpus = [r["not_run"] for r in rows if r["device"] == "cuda" and r["processes"] == 2]
    assert all(reason and "2 GPUs" in reason for reason in two_gpus)
    scaling.print_report(rows, 1, 2)
    assert "n/a" in capsys.readouterr().out


def test_scaling_measures_through_the_real_training():
    """One real cell (1 process, 1 step after the first); the 2-process cells train as tests/test_distributed.py
    does, so the suite does not spawn a third pair of ranks for a benchmark."""
    from minidetra.benchmarks.scaling import throughput

    assert throughput("cpu", "fp32", 1, 1, Path(__file__).resolve().parents[1] / "data_tiny", 1) > 0

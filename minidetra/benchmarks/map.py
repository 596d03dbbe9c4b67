"""Benchmark of the lane graph + map encoder (paper §3.1 "Map encoder") on this machine's CPU.

`python -m minidetra bench encoders [--data data_tiny] [--threads 2]` prints (after the LiDAR encoder), for the
`tiny` preset on a batch of 4 scenes and the `paper` preset on one scene: parameters, lane-graph size, the numpy
lane-graph build time, forward and forward+backward time per scene, and memory.

What is measured
  * times: median seconds per call from `timing.time_call` (at least `repeats` timed calls after one warm-up),
    divided by the batch size; the forward runs in eval mode under `torch.no_grad()`, forward+backward in train
    mode with a sum loss.
  * `saved_for_backward_mb`: bytes of the distinct tensors autograd keeps for the backward pass (counted with
    `torch.autograd.graph.saved_tensors_hooks`), i.e. the activation memory of one training step.
  * `peak_rss_mb`: the process's peak resident set size so far (`resource.getrusage`); it includes Python,
    torch and the data, so it is an upper bound, not the encoder's own footprint.
Scenes come from `data_root/split` when that folder holds a dataset, otherwise from the hand-made map of
`minidetra.map.examples` (then `source` says "handmade").
"""
from __future__ import annotations

import resource
from pathlib import Path

import torch

from minidetra.benchmarks.timing import time_call
from minidetra.config import get_config
from minidetra.map.encoder import MapEncoder
from minidetra.map.examples import make_toy_lanes, rigid_transform_lanes
from minidetra.map.lane_graph import build_lane_graph, collate_lane_graphs


def _scenes(batch: int, data_root: str | Path | None, split: str) -> tuple[list[dict], str]:
    if data_root is not None and (Path(data_root) / "manifest.json").is_file():
        from minidetra.data.dataset import SceneDataset
        ds = SceneDataset(data_root, split)
        if len(ds) >= batch:
            return [ds[i] for i in range(batch)], f"{data_root}/{split}"
    toy = make_toy_lanes()
    return [rigid_transform_lanes(toy, 0.5 * i, (2.0 * i, -1.0 * i)) for i in range(batch)], "handmade"


def bench_map_encoder(preset: str = "tiny", batch: int = 4, data_root: str | Path | None = "data_tiny",
                      split: str = "train", repeats: int = 5, seed: int = 0) -> dict:
    """Measure the map encoder of `preset` on `batch` scenes; returns a dict of figures (see module docstring)."""
    cfg = get_config(preset).model.map
    scenes, source = _scenes(batch, data_root, split)
    build_s = time_call(lambda: [build_lane_graph(s, cfg) for s in scenes], runs=repeats).median / batch
    lane_graph = collate_lane_graphs([build_lane_graph(s, cfg) for s in scenes])
    torch.manual_seed(seed)
    enc = MapEncoder(cfg)

    def forward() -> None:
        enc.eval()
        with torch.no_grad():
            enc(lane_graph)

    def forward_backward() -> None:
        enc.train()
        enc.zero_grad(set_to_none=True)
        enc(lane_graph)["tokens"].sum().backward()

    fwd = time_call(forward, runs=repeats).median
    fwd_bwd = time_call(forward_backward, runs=repeats).median

    saved: dict[tuple, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        key = (t.untyped_storage().data_ptr(), t.dtype)
        saved[key] = max(saved.get(key, 0), t.untyped_storage().nbytes())
        return t

    enc.train()
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = enc(lane_graph)
    out["tokens"].sum().backward()
    return {
        "preset": preset, "batch": batch, "source": source, "threads": torch.get_num_threads(),
        "parameters": sum(p.numel() for p in enc.parameters()),
        "nodes_per_scene": float(lane_graph["node_valid"].sum()) / batch,
        "edges_per_scene": float(lane_graph["edge_valid"].sum()) / batch,
        "graph_build_s_per_scene": build_s,
        "fwd_s_per_scene": fwd / batch,
        "fwd_bwd_s_per_scene": fwd_bwd / batch,
        "fwd_bwd_s_batch": fwd_bwd,
        "saved_for_backward_mb": sum(saved.values()) / 2**20,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def print_report(r: dict) -> None:
    """Print a `bench_map_encoder` result on one line."""
    print(f"map encoder [{r['preset']}, batch {r['batch']}, {r['source']}, {r['threads']} threads]: "
          f"{r['parameters']:,} parameters, {r['nodes_per_scene']:.0f} nodes / {r['edges_per_scene']:.0f} "
          f"edges per scene; graph build {1e3 * r['graph_build_s_per_scene']:.1f} ms, fwd "
          f"{1e3 * r['fwd_s_per_scene']:.1f} ms, fwd+bwd {1e3 * r['fwd_bwd_s_per_scene']:.1f} ms per scene "
          f"({1e3 * r['fwd_bwd_s_batch']:.1f} ms per batch); saved for backward "
          f"{r['saved_for_backward_mb']:.1f} MB, peak RSS {r['peak_rss_mb']:.0f} MB")

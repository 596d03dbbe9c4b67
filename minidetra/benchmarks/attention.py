"""Benchmark of the refinement transformer's attention layers (paper §3.2): what factorized self-attention,
deformable LiDAR attention and k-nearest map attention save against their global counterparts.

    python -m minidetra bench attention [--preset tiny] [--repeats 3] [--memory-budget-gb 4] [--no-memory]

Three comparisons, each as the number of queries N and the number of tokens grow (batch 1, forward pass in
eval mode under `torch.no_grad()`, at the preset's d, heads, F, T, k and l):

* self-attention: the three factorized layers (time, mode, object) against one *joint* layer over all N F T
  queries (same Eq. (1)-(2) structure, one attention with no mask). Theory, counting query-key pairs:
  (N F T)^2 / (N F T (N + F + T)) = N F T / (N + F + T).
* LiDAR: deformable attention of the t = 0 queries (heads * 3 levels * l points * 4 bilinear taps per query)
  against global attention to every token of the coarsest map (M = (L/16)^2 tokens, relative positional
  encoding per (object, token) pair). Theory, counting tokens read per query: M / (heads * 3 * l * 4).
* map: k-nearest map attention against global attention to all M map tokens, at the three map time steps.
  Theory: M / k.

Measured: `*_ms`, the minimum time per call (minimum, because this machine is shared) from `timing.time_call`:
at least `repeats` timed calls after one warm-up, more when they fit in 0.2 s; `*_mb`, the peak of the tensor
memory allocated during one call, from the memory events of `torch.profiler` (exact tensor bytes, inputs and
weights excluded). A "global" variant whose estimated
memory exceeds `memory_budget_gb` is not run (its time and memory are None); the row still gives the theory.
Ratios are global / local, next to two predictions: `theory_ratio`, the simple count above, and
`flops_ratio`, an analytic FLOP count that also includes the projections, pose-encoding MLPs and FFNs
(`flops_self_attention`, `flops_lidar`, `flops_map`) -- at small sizes those per-query costs, identical or
larger for the local variants, hide the savings. Inputs are random: the costs do not depend on the values.
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
from typing import Callable

import torch

from minidetra.benchmarks.timing import time_call
from minidetra.config import ModelConfig, get_config
from minidetra.lidar.encoder import bev_centroids
from minidetra.model.attention import (AttentionResidual, ModeSelfAttention, MultiHeadAttention,
                                       ObjectSelfAttention, PoseEncoding, TimeSelfAttention,
                                       relative_pose_features)
from minidetra.model.lidar_attention import LEVELS, LidarDeformableAttention, LidarGlobalAttention
from minidetra.model.map_attention import MapCrossAttention, map_time_steps

# (N values, grid sizes for the LiDAR rows, map-token counts M) per preset
SIZES = {"tiny": {"N": (8, 32, 128), "grid": (128, 256), "M": (256, 1024, 4096)},
         "paper": {"N": (50, 200, 400), "grid": (400, 800), "M": (500, 2000)}}


@contextlib.contextmanager
def _quiet_stderr():
    """Silence file descriptor 2 (this torch build's profiler prints start/stop lines there)."""
    saved = os.dup(2)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def peak_tensor_mb(fn: Callable[[], object]) -> float:
    """Peak of the tensor memory (MB) allocated while `fn` runs, from the profiler's allocation/free events."""
    from torch.profiler import ProfilerActivity, profile
    with _quiet_stderr(), profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    live = peak = 0
    for event in sorted(prof.events(), key=lambda e: e.time_range.start):
        live += event.self_cpu_memory_usage
        peak = max(peak, live)
    return peak / 1e6


def min_time_ms(fn: Callable[[], object], repeats: int = 3) -> float:
    """Minimum milliseconds per call of `fn()` at the current torch thread count (`timing.time_call`: at least
    `repeats` timed calls after one warm-up)."""
    return 1e3 * time_call(fn, runs=repeats).min


def flops_self_attention(N: int, F: int, T: int, d: int, ffn_mult: int) -> tuple[float, float]:
    """Analytic FLOPs (2 per multiply-add) of (three factorized layers, one joint layer) over N*F*T queries:
    per query and layer the pose-encoding MLP, q/k/v/output projections and FFN; then the attention itself,
    4 d per query-key pair (scores and weighted sum)."""
    L = N * F * T
    per_query = 2 * (4 * d + d * d) + 2 * 4 * d * d + 2 * 2 * ffn_mult * d * d
    return 3 * L * per_query + 4 * d * L * (N + F + T), L * per_query + 4 * d * L * L


def flops_lidar(N: int, F: int, d: int, C: int, heads: int, points: int, ffn_mult: int,
                tokens_all: int, tokens_coarse: int) -> tuple[float, float]:
    """Analytic FLOPs of (deformable, global) LiDAR attention for the N*F queries at t = 0.

    Deformable: value projection of all tokens of the 3 levels, offset/weight heads, 4 bilinear taps per point
    (2 d FLOPs per tap summed over heads), output projection and FFN. Global: projection of the coarse tokens,
    per (object, token) pair the pose-encoding MLP and the key/value projections, per query the attention over
    all M coarse tokens, output projection and FFN."""
    q = N * F
    tail = 2 * d * d + 2 * 2 * ffn_mult * d * d                                    # output projection + FFN
    samples = heads * LEVELS * points
    deform = 2 * tokens_all * C * d + q * (2 * d * 3 * samples + 2 * 4 * LEVELS * points * d + tail)
    pair = 2 * (4 * d + d * d) + 2 * 2 * d * d
    glob = 2 * tokens_coarse * C * d + N * tokens_coarse * pair + q * (2 * d * d + 4 * tokens_coarse * d + tail)
    return deform, glob


def flops_map(N: int, F: int, S: int, d: int, d_map: int, ffn_mult: int, M: int, k: int) -> tuple[float, float]:
    """Analytic FLOPs of (k-nearest, global) map attention for the N*F*S queries at the map time steps: token
    projection, per (query, token) pair the pose-encoding MLP and key/value projections and 4 d for the
    attention, per query the query/output projections and FFN; k-nearest adds the 3 M distance FLOPs per query."""
    q = N * F * S
    per_query = 2 * d * d + 2 * d * d + 2 * 2 * ffn_mult * d * d
    pair = 2 * (4 * d + d * d) + 2 * 2 * d * d + 4 * d
    knn = 2 * M * d_map * d + q * (per_query + k * pair + 3 * M)
    glob = 2 * M * d_map * d + q * (per_query + M * pair)
    return knn, glob


class JointSelfAttention(torch.nn.Module):
    """The baseline DeTra avoids: one attention over all N*F*T queries (absolute pose encoding), Eq. (1)-(2)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.pos, self.roi_half = PoseEncoding(cfg.d), cfg.lidar.roi_half
        self.attn = MultiHeadAttention(cfg.d, cfg.heads)
        self.residual = AttentionResidual(cfg.d, cfg.ffn_mult)

    def forward(self, Q: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        B, d = Q.shape[0], Q.shape[-1]
        pe = self.pos(relative_pose_features(torch.zeros_like(poses), poses[..., :2], poses[..., 2], self.roi_half))
        x = (Q + pe).reshape(B, -1, d)                                              # (B, N*F*T, d)
        out = self.attn(x, x, Q.reshape(B, -1, d))                                  # (B, N*F*T, d)
        return self.residual(Q, out.view(Q.shape))                                  # (B, N, F, T, d)


def _volume(cfg: ModelConfig, N: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    R = cfg.lidar.roi_half
    Q = torch.randn(1, N, cfg.num_modes, cfg.T, cfg.d, generator=gen)              # (1, N, F, T, d)
    poses = torch.cat([(torch.rand(1, N, cfg.num_modes, cfg.T, 2, generator=gen) * 2 - 1) * R,
                       torch.rand(1, N, cfg.num_modes, cfg.T, 1, generator=gen) * 6 - 3], dim=-1)
    return Q, poses


def _compare(local: Callable, glob: Callable, est_global_bytes: float, budget_gb: float, repeats: int,
             memory: bool) -> dict:
    row = {"local_ms": min_time_ms(local, repeats), "local_mb": peak_tensor_mb(local) if memory else None,
           "global_ms": None, "global_mb": None, "global_est_mb": est_global_bytes / 1e6}
    if est_global_bytes <= budget_gb * 1e9:
        row["global_ms"] = min_time_ms(glob, repeats)
        row["global_mb"] = peak_tensor_mb(glob) if memory else None
    row["time_ratio"] = None if row["global_ms"] is None else row["global_ms"] / row["local_ms"]
    measured = row["global_mb"] is not None and row["local_mb"]
    row["memory_ratio"] = row["global_mb"] / row["local_mb"] if measured else None
    return row


@torch.no_grad()
def bench_attention(preset: str = "tiny", sizes: dict | None = None, repeats: int = 3, threads: int = 1,
                    memory: bool = True, memory_budget_gb: float = 3.0) -> list[dict]:
    """Time and peak memory of local vs global attention (see the module docstring).

    Args:
        preset: "tiny" or "paper" (the widths, heads, F, T, k, l of that preset).
        sizes: {"N": [...], "grid": [...], "M": [...]} to override SIZES[preset].
        repeats: timed runs per measurement; threads: torch threads; memory: also measure peak memory.
        memory_budget_gb: global variants estimated above this are skipped.
    Returns:
        rows: dicts with keys comparison, preset, N, tokens, local, global, local_ms, global_ms, local_mb,
        global_mb, global_est_mb, time_ratio, memory_ratio (global / local), flops_ratio (the analytic FLOP
        models `flops_*`), theory_ratio (the simple count named in `theory`), theory.
    """
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    cfg = get_config(preset).model
    sizes = dict(SIZES[preset], **(sizes or {}))
    F, T, d, h = cfg.num_modes, cfg.T, cfg.d, cfg.heads
    rows = []

    # 1) factorized vs joint self-attention
    layers = [TimeSelfAttention(d, h, cfg.ffn_mult), ModeSelfAttention(d, h, cfg.ffn_mult),
              ObjectSelfAttention(d, h, cfg.ffn_mult, length_scale=cfg.lidar.roi_half)]
    joint = JointSelfAttention(cfg)
    for m in layers + [joint]:
        m.eval()
    for N in sizes["N"]:
        Q, poses = _volume(cfg, N, gen)
        valid = torch.ones(1, N, dtype=torch.bool)

        def factorized(Q=Q, poses=poses, valid=valid):
            x = Q
            for layer in layers:
                x = layer(x, poses, valid)
            return x

        L = N * F * T
        est = 4.0 * L * d * 8                 # the joint layer's activations (flash attention keeps O(L) memory)
        row = _compare(factorized, lambda Q=Q, poses=poses: joint(Q, poses), est, memory_budget_gb, repeats, memory)
        f_local, f_global = flops_self_attention(N, F, T, d, cfg.ffn_mult)
        rows.append({"comparison": "self-attention", "preset": preset, "N": N, "tokens": L,
                     "local": "factorized T+F+O", "global": "joint", **row, "flops_ratio": f_global / f_local,
                     "theory_ratio": L / (N + F + T), "theory": "pairs (NFT)^2 / (NFT (N+F+T))"})

    # 2) deformable vs global LiDAR attention (the t = 0 queries)
    for grid in sizes["grid"]:
        lcfg = dataclasses.replace(cfg.lidar, voxel_size=2 * cfg.lidar.roi_half / grid)
        gcfg = dataclasses.replace(cfg, lidar=lcfg)
        deform, glob = LidarDeformableAttention(gcfg).eval(), LidarGlobalAttention(gcfg).eval()
        R, C = lcfg.roi_half, lcfg.channels
        shapes = [grid // s for s in (4, 8, 16)]
        lidar = {"maps": [torch.randn(1, C, s, s, generator=gen) for s in shapes],
                 "centroids": [bev_centroids(R, s) for s in shapes]}
        M = shapes[-1] ** 2
        for N in sizes["N"]:
            Q, poses = _volume(cfg, N, gen)
            est = 5.0 * N * M * d * 4        # pairwise (object, token) encodings, keys and values
            row = _compare(lambda: deform(Q, poses, lidar), lambda: glob(Q, poses, lidar), est,
                           memory_budget_gb, repeats, memory)
            reads = h * LEVELS * cfg.lidar_offsets * 4
            f_local, f_global = flops_lidar(N, F, d, C, h, cfg.lidar_offsets, cfg.ffn_mult,
                                            sum(s * s for s in shapes), M)
            rows.append({"comparison": "lidar", "preset": preset, "N": N, "tokens": M,
                         "local": f"deformable ({reads} taps)", "global": "global (L/16)", **row,
                         "flops_ratio": f_global / f_local,
                         "theory_ratio": M / reads, "theory": "reads M_L/16 / (heads*3*l*4)"})

    # 3) k-nearest vs global map attention (the three map time steps)
    knn, glob = MapCrossAttention(cfg, "knn").eval(), MapCrossAttention(cfg, "global").eval()
    S = len(map_time_steps(T))
    for M in sizes["M"]:
        R = cfg.map.node_radius
        tokens = {"tokens": torch.randn(1, M, cfg.map.width, generator=gen),
                  "pose": torch.cat([(torch.rand(1, M, 2, generator=gen) * 2 - 1) * R,
                                     torch.rand(1, M, 1, generator=gen) * 6 - 3], dim=-1),
                  "valid": torch.ones(1, M, dtype=torch.bool)}
        for N in sizes["N"]:
            Q, poses = _volume(cfg, N, gen)
            est = 5.0 * N * F * S * M * d * 4
            row = _compare(lambda: knn(Q, poses, tokens), lambda: glob(Q, poses, tokens), est,
                           memory_budget_gb, repeats, memory)
            f_local, f_global = flops_map(N, F, S, d, cfg.map.width, cfg.ffn_mult, M, cfg.map_neighbours)
            rows.append({"comparison": "map", "preset": preset, "N": N, "tokens": M,
                         "local": f"knn (k={cfg.map_neighbours})", "global": "global", **row,
                         "flops_ratio": f_global / f_local,
                         "theory_ratio": M / cfg.map_neighbours, "theory": "pairs M / k"})
    return rows


def format_rows(rows: list[dict]) -> str:
    """A plain-text table of `bench_attention` rows."""
    def num(x, fmt):
        return format(x, fmt) if x is not None else "-".rjust(int(fmt.split(".")[0]))

    lines = [f"{'comparison':<15}{'preset':<7}{'N':>5}{'tokens':>8}  {'local ms':>9}{'global ms':>10}"
             f"{'local MB':>9}{'global MB':>10}{'time x':>8}{'mem x':>8}{'FLOPs x':>9}{'theory x':>9}  theory"]
    for r in rows:
        lines.append(f"{r['comparison']:<15}{r['preset']:<7}{r['N']:>5}{r['tokens']:>8}  {num(r['local_ms'], '9.1f')}"
                     f"{num(r['global_ms'], '10.1f')}{num(r['local_mb'], '9.1f')}{num(r['global_mb'], '10.1f')}"
                     f"{num(r['time_ratio'], '8.1f')}{num(r['memory_ratio'], '8.1f')}{r['flops_ratio']:9.1f}"
                     f"{r['theory_ratio']:9.1f}"
                     f"  {r['theory']}" + ("" if r["global_ms"] is not None or r["global_est_mb"] is None
                                           else f" (global skipped: est. {r['global_est_mb'] / 1e3:.1f} GB)"))
    return "\n".join(lines)


if __name__ == "__main__":                 # notebooks 05 and 06 cite `python -m minidetra.benchmarks.attention`
    import sys

    from minidetra.benchmarks.__main__ import main
    raise SystemExit(main(["attention", *sys.argv[1:]]))

"""Checks of the exercises of notebook 05, factorized self-attention (paper §3.2 "Self-attention").

Each `check_exercise_<n>` compares the learner's function with a computation of its own: a loop over token
pairs, joint attention with that block mask through minidetra's `MultiHeadAttention`, and an invariance (the
past does not see a changed future) (exercise 1); masks counted entry by entry (exercise 2); the pairwise
encoding materialised by the object attention's own encoder (exercise 3). A check that fails raises
AssertionError with what was expected, what came and a hint; it never prints the answer.
"""
from __future__ import annotations

import copy
import itertools
import math
from typing import Callable

import torch

from minidetra.exercises.nb00 import attempt, describe, require
from minidetra.model.attention import ObjectSelfAttention, TimeSelfAttention, relative_pose_features

# --- exercise 1: causal time attention ------------------------------------------------------------------------


def _causal_mask(N: int, F: int, T: int) -> torch.Tensor:
    """The reference: token i = (n, f, t) may attend to j = (n', f', t') iff n' = n, f' = f and t' <= t."""
    tokens = list(itertools.product(range(N), range(F), range(T)))                  # (n, f, t) order
    return torch.tensor([[a[0] == b[0] and a[1] == b[1] and b[2] <= a[2] for b in tokens] for a in tokens])


def _joint(layer: TimeSelfAttention, Q: torch.Tensor, poses: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The reference layer: one joint attention over all N F T queries restricted by a block mask (L, L)."""
    B, N, F, T, d = Q.shape
    x = (Q + layer.pos(layer.pose_features(poses))).reshape(B, N * F * T, d)
    out = layer.attn(x, x, Q.reshape(B, N * F * T, d), mask[None])
    return layer.residual(Q, out.view(B, N, F, T, d))


def check_exercise_1(causal_time_mask: Callable, causal_time_layer: Callable, layer: TimeSelfAttention) -> None:
    """Exercise 1: time attention in which step t only attends to steps t' <= t.

    causal_time_mask(N, F, T) -> (L, L) bool over the L = N F T tokens in (n, f, t) order (row: query, column:
    key). causal_time_layer(layer, Q (B, N, F, T, d), poses (B, N, F, T, 3)) -> (B, N, F, T, d): `layer`'s time
    attention, factorized (sequence T, batch B N F) with a (T, T) mask. References: a loop over token pairs;
    joint attention with that mask through `layer.attn`; an invariance: changing the queries of the late steps
    leaves the early steps' outputs unchanged.
    """
    for N, F, T in [(2, 2, 3), (4, 3, 5)]:
        got = attempt(1, causal_time_mask, N, F, T)
        expected = _causal_mask(N, F, T)
        require(isinstance(got, torch.Tensor) and got.shape == expected.shape and got.dtype == torch.bool, 1,
                f"for N, F, T = {N}, {F}, {T} expected a bool mask of shape {tuple(expected.shape)}, got "
                f"{describe(got)}", "one row per query token, one column per key token, in (n, f, t) order")
        if not torch.equal(got, expected):
            if torch.equal(got, expected.T):
                hint = "rows are queries and columns keys: query t may look at keys t' <= t, not t' >= t"
            elif torch.equal(got, expected | expected.T):
                hint = "that is the full time mask of section 2; keep only the keys t' <= t"
            else:
                hint = "same(n) & same(f) as in section 2, and t of the key <= t of the query"
            require(False, 1, f"for N, F, T = {N}, {F}, {T} your mask differs from the causal time mask in "
                              f"{int((got != expected).sum())} of {expected.numel()} entries", hint)
    g = torch.Generator().manual_seed(0)
    B, N, F, T, d = 2, 3, 2, 5, layer.pos.mlp[-1].out_features
    Q = torch.randn(B, N, F, T, d, generator=g)
    poses = torch.randn(B, N, F, T, 3, generator=g) * 5
    with torch.no_grad():
        got = attempt(1, causal_time_layer, layer, Q, poses)
        expected = _joint(layer, Q, poses, _causal_mask(N, F, T))
    require(isinstance(got, torch.Tensor) and got.shape == Q.shape, 1,
            f"for a volume (B, N, F, T, d) = {tuple(Q.shape)} expected an output of that shape, got {describe(got)}",
            "take B, N, F, T, d from Q.shape (the check's volume is not the notebook's)")
    if not torch.allclose(got, expected, atol=1e-5, rtol=1e-5):
        with torch.no_grad():
            full = _joint(layer, Q, poses, _causal_mask(N, F, T) | _causal_mask(N, F, T).T)   # all of a sequence
        hint = ("this is the full time attention; mask the keys of later steps" if
                torch.allclose(got, full, atol=1e-5) else
                "queries and keys get the pose encoding, values do not; the (T, T) mask broadcasts over the batch "
                "of B N F sequences; finish with layer.residual(Q, out)")
        require(False, 1, f"your layer differs from joint attention with the causal mask by up to "
                          f"{float((got - expected).abs().max()):.3g}", hint)
    late = Q.clone()
    late[:, :, :, 3:] = torch.randn(B, N, F, T - 3, d, generator=g)
    with torch.no_grad():
        changed = attempt(1, causal_time_layer, layer, late, poses)
    require(torch.allclose(changed[:, :, :, :3], got[:, :, :, :3], atol=1e-5), 1,
            "changing the queries of steps 3 and later changed the output of steps 0-2",
            "a causal step t must not read the keys or values of steps after t")
    print("exercise 1 passes: your causal mask equals a loop over token pairs, your factorized layer equals joint "
          "attention with it, and the early steps ignore the late ones")


# --- exercise 2: which attention compares the most pairs -----------------------------------------------------

def _pairs_by_mask(N: int, F: int, T: int) -> dict[str, int]:
    """The reference at small sizes: count the True entries of each block mask (all objects real)."""
    tokens = list(itertools.product(range(N), range(F), range(T)))
    same = {"time": (0, 1), "mode": (0, 2), "object": (1, 2)}                       # axes that must agree
    return {kind: sum(all(a[k] == b[k] for k in axes) for a in tokens for b in tokens)
            for kind, axes in same.items()}


def check_exercise_2(pair_counts: Callable) -> None:
    """Exercise 2: the (query, key) pairs each factorized attention compares, per head and layer.

    pair_counts(N, F, T) -> {"time": int, "mode": int, "object": int}, all objects real. References: the block
    masks of section 2 counted entry by entry at small sizes; at the paper's sizes (N, F, T = 400, 6, 11) the
    count of a mask with L = N F T rows and T, F or N keys per row.
    """
    for N, F, T in [(4, 3, 5), (1, 6, 11), (7, 2, 3)]:
        got = attempt(2, pair_counts, N, F, T)
        expected = _pairs_by_mask(N, F, T)
        require(isinstance(got, dict) and set(got) == set(expected), 2,
                f"expected a dict with the keys {sorted(expected)}, got "
                f"{sorted(got) if isinstance(got, dict) else describe(got)}",
                "return {'time': ..., 'mode': ..., 'object': ...}")
        wrong = {k: int(got[k]) for k in expected if int(got[k]) != expected[k]}
        require(not wrong, 2, f"for N, F, T = {N}, {F}, {T} the masks of section 2 hold "
                              f"{ {k: expected[k] for k in wrong} } pairs, you count {wrong}",
                "count the True entries of each block mask: L = N F T query tokens, each with the keys of its "
                "own sequence (T, F or N of them)")
    N, F, T = 400, 6, 11
    L, got = N * F * T, attempt(2, pair_counts, N, F, T)
    expected = {"time": L * T, "mode": L * F, "object": L * N}
    require({k: int(got[k]) for k in expected} == expected, 2,
            "at the paper's sizes your counts differ from the block masks'",
            "your function should hold for any N, F, T; compare it with the small sizes above")
    print("exercise 2 passes: your pair counts equal the block masks', at small sizes and at the paper's")


# --- exercise 3: the memory of a relative-pose object attention ----------------------------------------------

def _materialised_bytes(layer: ObjectSelfAttention, N: int, F: int, T: int, dtype: torch.dtype) -> int:
    """The reference: build the (F, T, N, N, d) pairwise encoding of one scene with the layer's own pose MLP and
    measure it."""
    g = torch.Generator().manual_seed(N)
    poses = torch.randn(F, T, N, 3, generator=g, dtype=dtype) * 10                  # (F, T, N, 3) one scene
    frame, other = poses[:, :, :, None], poses[:, :, None, :]                       # query i, key j
    features = relative_pose_features(frame, other[..., :2], other[..., 2], layer.length_scale)   # (F, T, N, N, 4)
    with torch.no_grad():
        encoding = copy.deepcopy(layer.pos).to(dtype)(features)                     # (F, T, N, N, d)
    return encoding.numel() * encoding.element_size()


def check_exercise_3(relative_encoding_bytes: Callable, layer: ObjectSelfAttention) -> None:
    """Exercise 3: the memory of one scene's pairwise pose encodings in an object attention.

    relative_encoding_bytes(N, F, T, d, bytes_per_float=4) -> int: the bytes of the tensor that holds one
    d-vector for every (query, key) pair of objects, in every (mode, time) slice of one scene. Reference: that
    tensor built with `layer`'s pose encoder, in float32 and float64, at small sizes, and measured.
    """
    d = layer.pos.mlp[-1].out_features
    for N, F, T, dtype in [(3, 2, 4, torch.float32), (5, 6, 11, torch.float32), (4, 3, 2, torch.float64)]:
        size = torch.empty((), dtype=dtype).element_size()
        got = attempt(3, relative_encoding_bytes, N, F, T, d, size)
        expected = _materialised_bytes(layer, N, F, T, dtype)
        require(isinstance(got, int) or (hasattr(got, "ndim") and got.ndim == 0) or isinstance(got, float), 3,
                f"expected a number of bytes, got {describe(got)}", "return an int")
        if not math.isclose(float(got), expected):
            absolute = F * T * N * d * size
            hint = ("that is the absolute encoding, one vector per query; the relative one has one per *pair*"
                    if math.isclose(float(got), absolute) else
                    "one d-vector of bytes_per_float-byte numbers for each of the N x N pairs of each of the F x T "
                    "(mode, time) slices")
            require(False, 3, f"for N, F, T, d = {N}, {F}, {T}, {d} in {dtype}: the encoding tensor holds {expected} "
                              f"bytes, you say {got}", hint)
    print("exercise 3 passes: your memory count equals the pairwise encoding built and measured at three sizes")

"""The total training objective (paper §3.3 "Learning"):

    L = L_init + sum over blocks i = 1..B of ( L_det^(i) + alpha * L_for^(i) ).

Every refinement block is matched to the ground truth separately (its boxes differ from the previous
block's) and supervised with the same losses. Entry 0 of `outputs["blocks"]` (the initial poses) is
supervised through the header's L_init only.
"""
from __future__ import annotations

from torch import Tensor

from minidetra.config import Config
from minidetra.losses.detection import detection_loss
from minidetra.losses.forecasting import forecasting_loss
from minidetra.losses.init_loss import init_loss
from minidetra.losses.matcher import HungarianMatcher


def total_loss(outputs: dict, batch: dict, cfg: Config) -> tuple[Tensor, dict[str, Tensor]]:
    """The DeTra loss of one batch.

    outputs: the model's dict (docs/design.md, "Model"): "header" {"heatmap", "box_params" and, with the direction
    branch, "direction"}, "blocks" (list of B + 1 dicts with boxes, logits, traj, scale, mode_logits),
    "query_valid" (B, N).
    batch: "boxes", "boxes_valid", "futures", "future_valid" (docs/design.md, "Data").
    Returns (loss, terms): the scalar loss with gradients, and detached scalars named "init/cls",
    "init/iou", "init/l1", "init/dir" (with the direction branch only), "init", "block{i}/det_cls",
    "block{i}/det_l1", "block{i}/det_giou", "block{i}/det", "block{i}/for_nll", "block{i}/for_cls", "block{i}/for",
    "block{i}/num_tp" and "total".
    """
    matcher = HungarianMatcher.from_config(cfg.loss)
    query_valid = outputs.get("query_valid")
    init = init_loss(outputs["header"], batch, cfg)
    loss = init["loss"]
    terms = {"init/cls": init["cls"], "init/iou": init["iou"], "init/l1": init["l1"]}
    if "direction" in outputs["header"]:                  # the header's direction branch (model/header.py)
        terms["init/dir"] = init["dir"]
    terms["init"] = init["loss"]
    for i, block in enumerate(outputs["blocks"][1:], start=1):
        matches = matcher(block["boxes"], block["logits"], batch["boxes"], batch["boxes_valid"], query_valid)
        det = detection_loss(block, batch, matches, cfg, query_valid)
        fore = forecasting_loss(block, batch, matches, cfg)
        loss = loss + det["loss"] + cfg.loss.alpha * fore["loss"]
        terms.update({f"block{i}/det_cls": det["cls"], f"block{i}/det_l1": det["l1"],
                      f"block{i}/det_giou": det["giou"], f"block{i}/det": det["loss"],
                      f"block{i}/for_nll": fore["nll"], f"block{i}/for_cls": fore["cls"],
                      f"block{i}/for": fore["loss"], f"block{i}/num_tp": fore["num_tp"]})
    terms["total"] = loss
    return loss, {name: value.detach() for name, value in terms.items()}

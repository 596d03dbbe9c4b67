"""DeTra's training losses (paper §3.3 "Learning"): focal loss, Laplacian NLL, Hungarian matching, L_init,
L_det, L_for and the total objective L = L_init + sum_i (L_det^(i) + alpha L_for^(i))."""
from minidetra.losses.detection import detection_loss, flatten_matches
from minidetra.losses.focal import focal_cost, sigmoid_focal_loss
from minidetra.losses.forecasting import forecasting_loss, laplace_nll, winner_modes
from minidetra.losses.init_loss import heatmap_targets, init_loss
from minidetra.losses.matcher import HungarianMatcher, box_l1_params
from minidetra.losses.total import total_loss

__all__ = ["sigmoid_focal_loss", "focal_cost", "laplace_nll", "winner_modes", "HungarianMatcher",
           "box_l1_params", "heatmap_targets", "init_loss", "detection_loss", "flatten_matches",
           "forecasting_loss", "total_loss"]

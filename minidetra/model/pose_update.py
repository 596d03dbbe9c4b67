"""The pose update U at the end of every refinement block: P^(i+1) = U(Q^(i+1), P^(i)) (paper §3.2, "Pose update").

Detection. The t = 0 queries, averaged over the modes, give a residual for the detection D = (x, y, l, w, theta, c):

    D^(i+1) = D^(i) + MLP( (1/F) sum_f Q_{t=0, f} )

and the new (x, y, theta) becomes the t = 0 pose of every mode.

Forecasting. A single-layer bidirectional GRU runs over the future queries of each (object, mode); an MLP per
step turns its hidden state into a Laplacian (mu_x, mu_y, sigma_x, sigma_y); headings come from finite
differences of the waypoints mu; an MLP on the time-mean of the GRU states gives each mode's logit.

Choices (the paper leaves them open):
* D is parametrised as (x, y, log l, log w, theta, logit c): additive residuals then keep sizes positive and
  the confidence a logit. The (dx, dy) residual is predicted in the object's frame (rotated by theta^(i)).
* mu are residuals in the object's t = 0 frame: the previous waypoints, expressed in the *previous* t = 0 frame,
  move by the MLP output and are mapped back with the *new* t = 0 pose. A correction of the detection thus
  carries the whole trajectory along, and the update is rotation-equivariant. The new pose enters mu as a
  constant (detached): without that, the forecasting loss -- ten waypoints, each a Laplace NLL -- pulls the
  detection's (x, y, theta) residual harder than the detection loss does (measured on a half-trained tiny
  model: 1-10x the gradient on the position rows of the detection MLP), and the blocks' boxes get *worse* than
  the header's. Each loss now trains its own output: L_det the detection, L_for the waypoints. The MLP output is scaled by
  SPEED_SCALE * t (metres), so a unit output means ~10 m/s, whatever the horizon of the step.
* sigma = softplus(.) + MIN_SCALE, along the ego x and y axes (the frame in which the loss compares).
* Headings: central differences of the waypoints (path starting at the new t = 0 position), a backward
  difference at the last step; below HEADING_MIN_DISP of displacement the previous heading is kept, so a
  parked car does not spin.
* The last layers of the detection and trajectory MLPs are initialised 10x smaller than PyTorch's default,
  so an untrained block moves poses gently.
* Query-volume ablations (F_q = 1 or T_q = 1): the trajectory MLP emits F / F_q modes and T_f / S steps per GRU
  step (S = T_f, or 1 when T_q = 1, where the GRU runs over the single t = 0 query), and the mode MLP F / F_q
  logits -- the supplementary's "we adjust the output dimensionality of the MLP in the pose update".
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from minidetra.angles import wrap_angle
from minidetra.config import ModelConfig
from minidetra.geometry import LOG_SIZE_RANGE, MIN_SCALE, MIN_SIZE, rotate
from minidetra.model.queries import query_volume_dims

SPEED_SCALE = 10.0        # m/s: a unit waypoint residual at time t moves SPEED_SCALE * t metres
HEADING_MIN_DISP = 0.25   # metres per 0.5 s step: below this the previous heading is kept


def boxes_to_det(boxes: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """(B, N, 5) boxes (x, y, l, w, theta) and (B, N) confidence logits -> D (B, N, 6) = (x, y, log l, log w,
    theta, logit)."""
    if boxes.shape[-1] != 5 or logits.shape != boxes.shape[:-1]:
        raise ValueError(f"boxes_to_det: expected boxes (..., 5) and logits (...), got "
                         f"{tuple(boxes.shape)} and {tuple(logits.shape)}")
    sizes = boxes[..., 2:4].clamp(min=MIN_SIZE).log()                              # (B, N, 2)
    return torch.cat([boxes[..., :2], sizes, boxes[..., 4:5], logits[..., None]], dim=-1)  # (B, N, 6)


def det_to_boxes(det: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """D (B, N, 6) -> boxes (B, N, 5) (x, y, l, w, theta) in metres / radians, and confidence logits (B, N)."""
    sizes = det[..., 2:4].clamp(*LOG_SIZE_RANGE).exp()                             # (B, N, 2)
    boxes = torch.cat([det[..., :2], sizes, wrap_angle(det[..., 4:5])], dim=-1)    # (B, N, 5)
    return boxes, det[..., 5]


def headings_from_waypoints(xy0: torch.Tensor, theta0: torch.Tensor, waypoints: torch.Tensor,
                            min_disp: float = HEADING_MIN_DISP) -> torch.Tensor:
    """Headings of future waypoints from central differences, stable for stationary objects.

    (Not the rule of `minidetra.metrics.occupancy.backward_difference_headings`, which OccAP uses for forecasts
    without headings: backward differences from the last moving waypoint, 0.1 m.)

    The path is p_0 = xy0, p_1..p_Tf = waypoints. Step s uses the central difference (p_{s+1} - p_{s-1}) / 2
    (exact for a circle driven at constant speed), the last step the backward difference p_Tf - p_{Tf-1}.
    Where that displacement is shorter than `min_disp` the previous heading is kept (theta0 before the first
    moving step).

    Args:
        xy0: (..., 2) position at t = 0 (metres); theta0: (...) heading at t = 0 (radians).
        waypoints: (..., Tf, 2) future positions (metres). min_disp: metres.
    Returns:
        (..., Tf) headings in (-pi, pi]. Gradients are finite everywhere (no atan2 at 0).

    A step whose displacement d has |d| >= min_disp is "moving" and gets atan2(d_y, d_x); a step that is not
    moving takes the heading of the last moving step before it (theta0, wrapped, if there is none). With
    Tf = 1 the only step uses the backward difference p_1 - p_0. Decide "moving" on detached values.
    """
    if waypoints.dim() < 2 or waypoints.shape[-1] != 2 or xy0.shape != (*waypoints.shape[:-2], 2) \
            or theta0.shape != waypoints.shape[:-2]:
        raise ValueError(f"headings_from_waypoints: expected xy0 (..., 2), theta0 (...), waypoints (..., Tf, 2); "
                         f"got {tuple(xy0.shape)}, {tuple(theta0.shape)}, {tuple(waypoints.shape)}")
    ### BEGIN SOLUTION pose_update
    Tf = waypoints.shape[-2]
    path = torch.cat([xy0[..., None, :], waypoints], dim=-2)                        # (..., Tf+1, 2)
    last = path[..., -1:, :] - path[..., -2:-1, :]                                 # (..., 1, 2)
    central = (path[..., 2:, :] - path[..., :-2, :]) / 2                           # (..., Tf-1, 2)
    diff = torch.cat([central, last], dim=-2)                                      # (..., Tf, 2)
    moving = (diff.detach() ** 2).sum(-1) >= min_disp ** 2                         # (..., Tf)
    safe = torch.where(moving[..., None], diff, torch.ones_like(diff))             # no atan2(0, 0)
    candidates = torch.cat([wrap_angle(theta0)[..., None],
                            torch.atan2(safe[..., 1], safe[..., 0])], dim=-1)      # (..., Tf+1)
    step = torch.arange(1, Tf + 1, device=waypoints.device).expand_as(moving)      # (..., Tf)
    source = torch.where(moving, step, torch.zeros_like(step)).cummax(dim=-1).values  # last moving step
    return candidates.gather(-1, source)                                           # (..., Tf)
    ### END SOLUTION


def _mlp(d_in: int, d_hidden: int, d_out: int, small_last: bool = False) -> nn.Sequential:
    mlp = nn.Sequential(nn.Linear(d_in, d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_out))
    if small_last:
        with torch.no_grad():
            mlp[-1].weight.mul_(0.1)
            mlp[-1].bias.zero_()
    return mlp


class PoseUpdate(nn.Module):
    """forward(Q (B, N, F_q, T_q, d), poses (B, N, F, T, 3), det (B, N, 6)) -> (poses (B, N, F, T, 3),
    det (B, N, 6), outputs) with outputs = {"boxes" (B, N, 5), "logits" (B, N), "traj" (B, N, F, Tf, 3),
    "scale" (B, N, F, Tf, 2), "mode_logits" (B, N, F)}; poses and boxes in the ego frame (metres, radians)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        F_q, T_q = query_volume_dims(cfg)
        d = cfg.d
        self.F, self.Tf, self.dt = cfg.num_modes, cfg.future_steps, cfg.future_dt
        self.modes_per_query = cfg.num_modes // F_q                                # r_F
        self.steps_per_query = cfg.future_steps if T_q == 1 else 1                 # r_T
        self.det_mlp = _mlp(d, d, 6, small_last=True)
        self.gru = nn.GRU(d, d, num_layers=1, batch_first=True, bidirectional=True)
        self.traj_mlp = _mlp(2 * d, d, self.modes_per_query * self.steps_per_query * 4, small_last=True)
        self.mode_mlp = _mlp(2 * d, d, self.modes_per_query)

    def forward(self, Q: torch.Tensor, poses: torch.Tensor,
                det: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Shapes in the class docstring. Step 3 decodes the waypoints (module docstring, "Choices"): express the
        previous waypoints in the previous t = 0 frame of their mode, rel_old = R(-theta0_old) (p_t - xy0_old);
        move them by the MLP output, rel_new = rel_old + raw[..., :2] * SPEED_SCALE * t with t = dt * (1 .. Tf)
        seconds; map them back with the *new* detection pose, detached (no forecasting gradient into the box):
        mu = xy + R(theta) rel_new (B, N, F, Tf, 2).
        `rotate(v, angle)` turns vectors counter-clockwise by angle (broadcasting).
        """
        B, N, F_q, T_q, d = Q.shape
        if poses.shape != (B, N, self.F, self.Tf + 1, 3) or det.shape != (B, N, 6):
            raise ValueError(f"PoseUpdate: expected poses {(B, N, self.F, self.Tf + 1, 3)} and det {(B, N, 6)}, "
                             f"got {tuple(poses.shape)} and {tuple(det.shape)}")
        # 1) detection residual from the mode-mean of the t = 0 queries (dx, dy in the object's frame)
        delta = self.det_mlp(Q[:, :, :, 0].mean(dim=2))                             # (B, N, 6)
        theta_old = det[..., 4]                                                     # (B, N)
        xy = det[..., :2] + rotate(delta[..., :2], theta_old)                       # (B, N, 2)
        theta = wrap_angle(theta_old + delta[..., 4])                               # (B, N)
        det_new = torch.cat([xy, det[..., 2:4] + delta[..., 2:4], theta[..., None],
                             det[..., 5:6] + delta[..., 5:6]], dim=-1)              # (B, N, 6)

        # 2) bidirectional GRU over the future queries of each (object, mode)
        x = Q[:, :, :, 1:] if T_q > 1 else Q[:, :, :, :1]                           # (B, N, F_q, S, d)
        S = x.shape[3]
        h, _ = self.gru(x.reshape(B * N * F_q, S, d))                               # (B*N*F_q, S, 2d)
        raw = self.traj_mlp(h).view(B, N, F_q, S, self.modes_per_query, self.steps_per_query, 4)
        raw = raw.permute(0, 1, 2, 4, 3, 5, 6).reshape(B, N, self.F, self.Tf, 4)    # (B, N, F, Tf, 4)
        mode_logits = self.mode_mlp(h.mean(dim=1)).view(B, N, self.F)               # (B, N, F)

        # 3) waypoints: residuals in the t = 0 frame, carried along by the new detection pose
        ### BEGIN SOLUTION pose_update
        xy0_old, theta0_old = poses[:, :, :, 0, :2], poses[:, :, :, 0, 2]           # (B, N, F, 2), (B, N, F)
        rel_old = rotate(poses[:, :, :, 1:, :2] - xy0_old[:, :, :, None],
                         -theta0_old[:, :, :, None])                                # (B, N, F, Tf, 2)
        t = self.dt * torch.arange(1, self.Tf + 1, device=Q.device, dtype=Q.dtype)  # (Tf,) seconds
        rel_new = rel_old + raw[..., :2] * (SPEED_SCALE * t)[:, None]               # (B, N, F, Tf, 2)
        xy_a, theta_a = xy.detach(), theta.detach()                                 # anchor: no gradient back
        mu = xy_a[:, :, None, None] + rotate(rel_new, theta_a[:, :, None, None])    # (B, N, F, Tf, 2)
        ### END SOLUTION
        scale = F.softplus(raw[..., 2:]) + MIN_SCALE                                # (B, N, F, Tf, 2)
        xy0 = xy[:, :, None].expand(B, N, self.F, 2)                                # (B, N, F, 2)
        theta0 = theta[:, :, None].expand(B, N, self.F)                             # (B, N, F)
        heading = headings_from_waypoints(xy0, theta0, mu)                          # (B, N, F, Tf)

        # 4) the new pose volume: the detection at t = 0 for all modes, the waypoints after
        present = torch.cat([xy0, theta0[..., None]], dim=-1)[:, :, :, None]        # (B, N, F, 1, 3)
        future = torch.cat([mu, heading[..., None]], dim=-1)                        # (B, N, F, Tf, 3)
        poses_new = torch.cat([present, future], dim=3)                             # (B, N, F, T, 3)
        boxes, logits = det_to_boxes(det_new)
        outputs = {"boxes": boxes, "logits": logits, "traj": future, "scale": scale, "mode_logits": mode_logits}
        return poses_new, det_new, outputs

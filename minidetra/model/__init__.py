"""DeTra's model: the initial pose header, the query / pose volumes and the refinement transformer (paper §3.2).

Files: `queries.py` (query volume Q^(0), pose volume P^(0)), `attention.py` (Eq. (1)-(2) and the factorized
time / mode / object self-attentions), `lidar_attention.py` (deformable LiDAR cross-attention),
`map_attention.py` (k-nearest map cross-attention), `pose_update.py` (detection residual, bi-GRU Laplacian
waypoints, headings, mode logits) and `refinement.py` (one refinement block).
"""
from minidetra.model.pose_update import PoseUpdate, boxes_to_det, det_to_boxes, headings_from_waypoints
from minidetra.model.queries import QueryVolume, anchor_poses, initial_pose_volume
from minidetra.model.refinement import RefinementBlock

__all__ = ["PoseUpdate", "QueryVolume", "RefinementBlock", "anchor_poses", "boxes_to_det", "det_to_boxes",
           "headings_from_waypoints", "initial_pose_volume"]

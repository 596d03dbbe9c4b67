"""HD map -> lane graph -> map tokens (paper §3.1 "Map encoder").

* `lane_graph`: nodes every 3 m along lane centrelines, successor / predecessor / left / right edges.
* `encoder`: LaneGCN-style graph network with GoRela relative positional encodings -> map tokens with poses.
"""
from minidetra.map.encoder import MapEncoder, relative_pose_encoding
from minidetra.map.lane_graph import (EDGE_TYPE_NAMES, FEATURE_NAMES, LEFT, PREDECESSOR, RIGHT, SUCCESSOR,
                                      LaneGraphTransform, build_lane_graph, collate_lane_graphs)

__all__ = ["MapEncoder", "relative_pose_encoding", "build_lane_graph", "collate_lane_graphs",
           "LaneGraphTransform", "EDGE_TYPE_NAMES", "FEATURE_NAMES", "SUCCESSOR", "PREDECESSOR", "LEFT", "RIGHT"]

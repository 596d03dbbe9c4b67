"""The LiDAR encoder (paper §3.1, supplementary §A.1): voxelization + PointNet, a dynamic-conv / SE ResNet
backbone, and multi-scale deformable attention fusion, producing BEV LiDAR tokens with centroids."""
from minidetra.lidar.deformable import MSDeformAttn, flatten_levels, ms_deform_sample
from minidetra.lidar.encoder import LidarEncoder, bev_centroids

__all__ = ["LidarEncoder", "MSDeformAttn", "bev_centroids", "flatten_levels", "ms_deform_sample"]

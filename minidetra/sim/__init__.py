"""The toy-world simulator (SPEC §5): roads, traffic, a ray-cast LiDAR, and scenes in the on-disk schema.

Read in this order: `roads.py` (the map), `traffic.py` (how vehicles move), `lidar.py` (how the sensor sees),
`scene.py` (how a simulation becomes one scene's arrays). The entry point is `generate_scene(seed, cfg)`.
"""
from minidetra.sim.scene import World, generate_scene, simulate_world

__all__ = ["generate_scene", "simulate_world", "World"]

"""Scenes on disk and in batches: the format (`schema`), reading/writing/checking (`io`), the torch dataset and
collate (`dataset`), rotation/mirror augmentation (`augment`), a hand-made example scene (`handmade`) and
data-card statistics (`stats`).

`SceneDataset`, `collate_scenes` and `split_lanes` need torch; they are imported on first use (PEP 562
`__getattr__` below) so that `python -m minidetra check-data` and the simulator start without loading torch.
"""
from minidetra.data.augment import SceneAugment, augmented, reflect_scene, rotate_scene
from minidetra.data.handmade import handmade_scene
from minidetra.data.io import (DataError, SPLITS, check_data, load_scene, read_manifest, save_scene, scene_seed,
                               validate_scene, write_manifest)

_TORCH_NAMES = {"SceneDataset": "dataset", "collate_scenes": "dataset", "split_lanes": "dataset"}

__all__ = ["DataError", "SPLITS", "SceneAugment", "SceneDataset", "augmented", "check_data", "collate_scenes",
           "handmade_scene", "load_scene", "read_manifest", "reflect_scene", "rotate_scene", "save_scene",
           "scene_seed", "split_lanes", "validate_scene", "write_manifest"]


def __getattr__(name: str):
    if name in _TORCH_NAMES:
        import importlib
        return getattr(importlib.import_module(f"minidetra.data.{_TORCH_NAMES[name]}"), name)
    raise AttributeError(f"module 'minidetra.data' has no attribute {name!r}")

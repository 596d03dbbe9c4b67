"""Statistics of a data folder, for the data card (`data_tiny/README.md`) and notebook 00.

Refresh the card's table with `python -m minidetra.data.stats data_tiny`.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from minidetra.data.schema import BEHAVIOURS


def scene_statistics(scenes: Iterable[Mapping[str, np.ndarray]]) -> dict:
    """Summary numbers over scenes (dicts of `SCENE_ARRAYS`).

    Returns: scenes; objects_per_scene and points_per_scene as (mean, min, max); lanes_per_scene (mean);
    points_per_object_median; share_dynamic, share_branching, share_partly_invalid_future (fractions of all
    objects); behaviour counts {name: count}.
    """
    objects, points, lanes, per_object = [], [], [], []
    dynamic = branching = partly_invalid = 0
    behaviour = np.zeros(len(BEHAVIOURS), np.int64)
    for scene in scenes:
        objects.append(len(scene["boxes"]))
        points.append(len(scene["points"]))
        lanes.append(len(scene["lane_width"]))
        per_object.extend(scene["num_points"].tolist())
        dynamic += int(scene["dynamic"].sum())
        branching += int(scene["branching"].sum())
        partly_invalid += int((~scene["future_valid"]).any(axis=1).sum())
        behaviour += np.bincount(scene["behaviour"].astype(np.int64), minlength=len(BEHAVIOURS))
    if not objects:
        raise ValueError("scene_statistics needs at least one scene")
    total = max(sum(objects), 1)

    def spread(values: list[int]) -> tuple[float, int, int]:
        return float(np.mean(values)), int(np.min(values)), int(np.max(values))

    return {"scenes": len(objects), "objects": sum(objects), "objects_per_scene": spread(objects),
            "points_per_scene": spread(points), "lanes_per_scene": float(np.mean(lanes)),
            "points_per_object_median": float(np.median(per_object)) if per_object else 0.0,
            "share_dynamic": dynamic / total, "share_branching": branching / total,
            "share_partly_invalid_future": partly_invalid / total,
            "behaviour": {name: int(c) for name, c in zip(BEHAVIOURS, behaviour)}}


def statistics_markdown(stats_by_split: Mapping[str, dict]) -> str:
    """A markdown table, one column per split, of `scene_statistics` results."""
    splits = list(stats_by_split)
    rows = [("scenes", lambda s: f"{s['scenes']}"),
            ("objects (targets), total", lambda s: f"{s['objects']}"),
            ("objects per scene, mean (min-max)", lambda s: "{:.1f} ({}-{})".format(*s["objects_per_scene"])),
            ("LiDAR points per scene, mean (min-max)", lambda s: "{:.0f} ({}-{})".format(*s["points_per_scene"])),
            ("LiDAR points per object, median", lambda s: f"{s['points_per_object_median']:.0f}"),
            ("lanes per scene, mean", lambda s: f"{s['lanes_per_scene']:.1f}"),
            ("share of dynamic objects", lambda s: f"{100 * s['share_dynamic']:.1f} %"),
            ("share of objects whose futures branch", lambda s: f"{100 * s['share_branching']:.1f} %"),
            ("share with partly invalid futures", lambda s: f"{100 * s['share_partly_invalid_future']:.1f} %")]
    rows += [(f"behaviour '{name}'", lambda s, name=name: f"{s['behaviour'][name]}") for name in BEHAVIOURS]
    lines = ["| | " + " | ".join(splits) + " |", "|---|" + "---|" * len(splits)]
    lines += [f"| {label} | " + " | ".join(fmt(stats_by_split[sp]) for sp in splits) + " |" for label, fmt in rows]
    return "\n".join(lines)


def folder_statistics(root: str | Path) -> dict[str, dict]:
    """`scene_statistics` of every split of a data folder (validated while loading)."""
    from minidetra.data.dataset import SceneDataset
    from minidetra.data.io import read_manifest

    splits = read_manifest(root)["splits"]
    return {split: scene_statistics(SceneDataset(root, split)[i] for i in range(splits[split]["num_scenes"]))
            for split in splits}


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit("usage: python -m minidetra.data.stats DATA_DIR")
    print(statistics_markdown(folder_statistics(sys.argv[1])))

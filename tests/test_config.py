"""Configs: presets build, JSON round trip is exact, bad keys are errors."""
import dataclasses
import json
from pathlib import Path

import pytest

from minidetra.config import (Config, LidarEncoderConfig, MapEncoderConfig, WorldConfig, from_dict, get_config, paper,
                              tiny, to_dict)


@pytest.mark.parametrize("name", ["tiny", "paper", "av2"])
def test_preset_round_trip(name):
    cfg = get_config(name)
    again = from_dict(Config, json.loads(json.dumps(to_dict(cfg))))
    assert again == cfg


def test_paper_preset_has_paper_sizes():
    m = get_config("paper").model
    assert (m.num_queries, m.num_modes, m.T, m.d, m.num_blocks) == (400, 6, 11, 128, 3)
    assert (m.map_neighbours, m.lidar_offsets, m.attention_order) == (4, 4, "LMTFO")
    assert m.lidar.grid_size == 800 and m.lidar.voxel_size == 0.1 and m.lidar.channels == 128


def test_unknown_preset_and_keys():
    with pytest.raises(ValueError, match="unknown config preset"):
        get_config("huge")
    with pytest.raises(ValueError, match="unknown config keys"):
        from_dict(Config, {"model": {"nope": 1}})


def test_sweep_times():
    assert WorldConfig().sweep_times == (-0.4, -0.3, -0.2, -0.1, 0.0)


def test_a_renamed_field_is_read_under_its_old_name():
    """MapEncoderConfig.map_half (a disc's radius, not the world's square map_half) is now node_radius; configs
    written before (ablation job records) still load, and equal today's."""
    from minidetra.checkpoint import read_checkpoint

    old = to_dict(tiny())
    old["model"]["map"]["map_half"] = old["model"]["map"].pop("node_radius")
    assert from_dict(Config, old) == tiny()
    shipped = read_checkpoint(Path(__file__).resolve().parents[1] / "checkpoints" / "tiny" / "model.pt")
    assert shipped["config"] == tiny()                                # and the shipped checkpoint's is today's tiny


def test_nested_configs_are_read_from_the_type_hints():
    cfg = from_dict(Config, to_dict(paper()))
    assert type(cfg.model.lidar) is LidarEncoderConfig and type(cfg.model.map) is MapEncoderConfig


@pytest.mark.parametrize("field, value", [("lidar_attention", "sparse"), ("map_attention", "all"),
                                          ("pose_init", "random")])
def test_a_string_option_is_checked_once_when_the_config_is_made(field, value):
    with pytest.raises(ValueError, match=f"^{field} must be one of .*; got '{value}'$"):
        dataclasses.replace(tiny().model, **{field: value})
    with pytest.raises(ValueError, match="^precision must be one of 'fp32', 'bf16'; got 'fp16'$"):
        dataclasses.replace(tiny().train, precision="fp16")


def test_a_model_and_data_with_other_waypoints_do_not_meet(tmp_path):
    """future_steps / future_dt live in the world (the data) and the model: training on data whose futures have
    other waypoints is refused in one line naming the manifest (it failed later, or silently mis-scored)."""
    from minidetra.config import waypoint_mismatch
    from minidetra.data.io import DataError
    from minidetra.train import train

    world, model = WorldConfig(), tiny().model
    assert waypoint_mismatch(model, world) is None and waypoint_mismatch(paper().model, world) is None
    other = dataclasses.replace(model, future_steps=6, future_dt=1.0)
    assert waypoint_mismatch(other, world) == ("the data's futures have 10 waypoints every 0.5 s, the model's 6 "
                                               "every 1 s")
    data = Path(__file__).resolve().parents[1] / "data_tiny"
    cfg = dataclasses.replace(tiny(), model=other)
    with pytest.raises(DataError, match=r"manifest\.json: the data's futures have 10 waypoints"):
        train(cfg, tmp_path / "run", data, progress=False)
    assert not (tmp_path / "run" / "config.json").exists()

"""Configs: presets build, JSON round trip is exact, bad keys are errors."""
import json

import pytest

from minidetra.config import Config, WorldConfig, from_dict, get_config, to_dict


@pytest.mark.parametrize("name", ["tiny", "paper"])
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

"""Checkpoint configs are checked like CLI arguments before a planner is built from them."""

import json
import os
from dataclasses import dataclass

import pytest
import torch

from curation.errors import ActiveADError
from curation.planner import CheckpointConfigError, ConfigValueError, checked_config, get_planner


def _write(path, planner, config, state=None):
    torch.save({"format": "activead.checkpoint/v1", "planner": planner,
                "config": config if isinstance(config, str) else json.dumps(config), "state": state or {}}, path)
    return str(path)


@pytest.mark.parametrize("planner,config,message", [
    ("lidar-bev", {"half_range": 32.0, "resolution": 0.001}, "config field 'resolution': 0.001 is outside [0.01, 10]"),
    ("lidar-bev", {"resolution": 0}, "config field 'resolution': 0 is outside"),
    ("lidar-bev", {"half_range": 500.0, "resolution": 0.5}, "config fields half_range=500.0, resolution=0.5: BEV grid cells per side (2·half_range/resolution) = 2000.0 is outside [4, 512]"),
    ("lidar-bev", {"half_range": 16000.0}, "config field 'half_range': 16000.0 is outside [1, 500]"),
    ("lidar-bev", {"gird": 3}, "config field 'gird' is unknown"),
    ("lidar-bev", {"epochs": "20"}, "config field 'epochs': \"20\" is not an integer"),
    ("lidar-bev", {"width": 16.5}, "config field 'width': 16.5 is not an integer"),
    ("lidar-bev", '{"lr": NaN}', "config field 'lr': NaN is not a finite number"),
    ("lidar-bev", [1, 2], "field 'config' is a list, not an object"),
    ("ego-mlp", {"hidden": 10 ** 9}, "config field 'hidden': 1000000000 is outside [1, 4096]"),
    ("ego-mlp", {"hidden": 64, "extra": True}, "config field 'extra' is unknown"),
    ("ego-mlp", {"hidden": 64}, "field 'state' does not fit the config"),
])
def test_a_hostile_config_is_one_error_naming_file_and_field(tmp_path, planner, config, message):
    path = _write(tmp_path / "ck.pt", planner, config)
    with pytest.raises(CheckpointConfigError) as e:
        get_planner(planner).load(path)
    text = str(e.value)
    assert text.startswith(path) and message in text and "\n" not in text


def test_a_saved_planner_loads_back(tmp_path):
    from model.reference import _MLP, EgoMLP, FittedEgoMLP

    fitted = FittedEgoMLP(EgoMLP(hidden=8).config, _MLP(8))
    fitted.save(str(tmp_path / "ok.pt"))
    back = EgoMLP().load(str(tmp_path / "ok.pt"))
    assert back.config.hidden == 8


def test_bounds_and_derived_sizes():
    @dataclass
    class C:
        n: int = 4
        x: float = 1.0
        name: str = "a"
        flag: bool = True
        BOUNDS = {"n": (1, 10), "cells (n/x)": (lambda c: c["n"] / c["x"], 0, 8, ("n", "x"))}

    assert checked_config("f", {"n": 3, "x": 2}, C) == {"n": 3, "x": 2.0}
    with pytest.raises(CheckpointConfigError) as e:
        checked_config("f", {"n": 9, "x": 0.5, "name": "b"}, C)
    assert str(e.value) == "f: config fields n=9, x=0.5: cells (n/x) = 18.0 is outside [0, 8]"
    with pytest.raises(CheckpointConfigError, match="'name': 3 is not a str"):
        checked_config("f", {"name": 3}, C)
    with pytest.raises(CheckpointConfigError, match="'flag': 1 is not a boolean"):
        checked_config("f", {"flag": 1}, C)
    with pytest.raises(CheckpointConfigError, match="'n': true is not an integer"):
        checked_config("f", {"n": True}, C)


class _RunsCode:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_checkpoint_that_would_run_code_is_one_line_and_runs_nothing(tmp_path):
    """torch's weights-only refusal is several lines of advice (among them: load it with
    weights_only=False); the error keeps only its reason, in one line, and nothing runs."""
    from curation.planner import read_checkpoint

    marker = tmp_path / "ran"
    path = str(tmp_path / "evil.pt")
    torch.save({"format": "activead.checkpoint/v1", "state": _RunsCode(marker)}, path)
    with pytest.raises(ActiveADError) as e:
        read_checkpoint(path)
    text = str(e.value)
    assert "\n" not in text and text.startswith(f"{path}: not a readable checkpoint (UnpicklingError: "), text
    assert "posix.system" in text and "weights_only" not in text, text
    assert not marker.exists()


@pytest.mark.parametrize("planner,options,message", [
    ("lidar-bev", {"epochs": 0}, "LidarBEVConfig: option 'epochs': 0 is outside [1, 100000]"),
    ("lidar-bev", {"width": 0}, "LidarBEVConfig: option 'width': 0 is outside [1, 256]"),
    ("lidar-bev", {"lr": float("nan")}, "LidarBEVConfig: option 'lr': NaN is not a finite number"),
    ("lidar-bev", {"batch_size": "64"}, "LidarBEVConfig: option 'batch_size': \"64\" is not an integer"),
    ("lidar-bev", {"labels": 1}, "LidarBEVConfig: option 'labels': 1 is not a boolean"),
    ("lidar-bev", {"half_range": 400.0}, "LidarBEVConfig: options half_range=400.0, resolution=0.5: BEV grid cells "
                                         "per side (2·half_range/resolution) = 1600.0 is outside [4, 512]"),
    ("motion-bev", {"score_min": 2.0}, "LidarBEVConfig: option 'score_min': 2.0 is outside [0, 1]"),
    ("map-bev-prior", {"width": 0}, "LidarBEVConfig: option 'width': 0 is outside [1, 256]"),
    ("agent-bev", {"dim": 63}, "AgentBEVConfig: options dim=63, heads=4: dim modulo heads"),
    ("ego-mlp", {"hidden": 0}, "EgoMLPConfig: option 'hidden': 0 is outside [1, 4096]"),
])
def test_an_option_out_of_bounds_fails_as_the_planner_is_built(planner, options, message):
    """The options a planner is built with are checked like a checkpoint's config: one line naming the
    option, before any training (a width of 0 used to fail inside torch, a NaN lr to train on NaNs)."""
    with pytest.raises(ConfigValueError) as e:
        get_planner(planner, **options)
    assert str(e.value).startswith(f"planner '{planner}': {message}") and "\n" not in str(e.value)


def test_options_inside_the_bounds_build():
    assert get_planner("lidar-bev", epochs=1, lr=1, history_step_s=0.25).config.lr == 1
    assert get_planner("ego-mlp", hidden=4096).config.hidden == 4096


@pytest.mark.parametrize("config,message", [
    ("[" * 100_000 + "]" * 100_000, "field 'config' is not JSON (maximum recursion depth"),
    ('{"hidden": ' + "9" * 5000 + "}", "field 'config' is not JSON (Exceeds the limit"),
])
def test_a_config_too_deep_or_too_long_is_one_line(tmp_path, config, message):
    path = _write(tmp_path / "ck.pt", "ego-mlp", config)
    with pytest.raises(ActiveADError) as e:
        get_planner("ego-mlp").load(path)
    assert str(e.value).startswith(path) and message in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("state,message", [
    ({5: torch.zeros(1)}, "field 'state': entry 5 holds a torch.float32 tensor"),
    ({"net.0.weight": 3}, "field 'state': entry \"net.0.weight\" holds int"),
    ({"net.0.weight": torch.zeros(2, dtype=torch.complex64)}, "holds a torch.complex64 tensor"),
])
def test_a_state_of_other_keys_or_values_is_one_line(tmp_path, state, message):
    """An int key used to be an AttributeError from torch; a complex tensor loaded with a warning."""
    path = _write(tmp_path / "ck.pt", "ego-mlp", {"hidden": 64}, state)
    with pytest.raises(CheckpointConfigError) as e:
        get_planner("ego-mlp").load(path)
    assert str(e.value).startswith(path) and message in str(e.value) and "\n" not in str(e.value)

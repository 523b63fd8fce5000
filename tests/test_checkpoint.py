"""Checkpoints: round trip (identical outputs), weights_only loading, clear errors; presets and config."""

import numpy as np
import pytest
import torch

from bevdiffloc_core.bev import BEVConfig
from bevdiffloc_core.checkpoint import FORMAT_VERSION, CheckpointError, load_checkpoint, save_checkpoint
from bevdiffloc_core.model import (
    BEVDiffLoc,
    ConfigError,
    ModelConfig,
    PoseCodec,
    count_parameters,
    get_preset,
)

torch.set_num_threads(1)

MAP = {"frame_id": "map", "origin": np.array([100.0, 200.0, 0.0]), "bounds": [-50.0, -60.0, 150.0, 80.0]}


def tiny_config(**kw) -> ModelConfig:
    return ModelConfig(bev=BEVConfig(half_size=8.0, resolution=0.5, leaf=0.5, saturation=5), cnn_stem=4,
                       cnn_widths=(4, 8), cnn_blocks=(1, 1), vit_dim=16, vit_depth=1, vit_heads=2,
                       den_dim=32, den_layers=1, den_heads=2, den_ff=64, den_time_dim=16, name="tiny", **kw)


@pytest.fixture()
def saved(tmp_path):
    torch.manual_seed(0)
    model = BEVDiffLoc(tiny_config())
    with torch.no_grad():  # non-trivial BN statistics must survive the round trip too
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
    model.eval()
    path = save_checkpoint(tmp_path / "m.pt", model, pose_stats=PoseCodec([10.0, -5.0], [30.0, 20.0]),
                           map_info=MAP, train_info={"epochs": 3, "loss": np.float32(0.5)})
    return model, path


def test_round_trip_gives_identical_outputs(saved):
    model, path = saved
    loaded, meta = load_checkpoint(path)
    assert not loaded.training
    assert loaded.config == model.config
    img = torch.rand(2, 1, 32, 32, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        torch.testing.assert_close(loaded.encode(img), model.encode(img), atol=0, rtol=0)
        f = torch.randn(2, 3, 16, generator=torch.Generator().manual_seed(2))
        x = torch.randn(2, 3, 4, generator=torch.Generator().manual_seed(3))
        k = torch.tensor([5, 70])
        torch.testing.assert_close(loaded.denoise(x, k, f), model.denoise(x, k, f), atol=0, rtol=0)
    assert meta["format_version"] == FORMAT_VERSION
    assert meta["pose_stats"] == {"mean_xy": [10.0, -5.0], "std_xy": [30.0, 20.0]}
    assert meta["map_info"] == {"frame_id": "map", "origin": [100.0, 200.0, 0.0],
                                "bounds": [-50.0, -60.0, 150.0, 80.0]}
    assert meta["train_info"] == {"epochs": 3, "loss": 0.5}
    codec = meta["codec"]
    np.testing.assert_allclose(codec.decode(codec.encode([[1.0, 2.0, 0.3]])), [[1.0, 2.0, 0.3]])


def test_file_loads_with_weights_only(saved):
    _, path = saved
    obj = torch.load(path, weights_only=True)
    assert obj["format"] == "bevdiffloc" and obj["config"]["bev"]["resolution"] == 0.5
    assert not list(path.parent.glob("*.tmp"))


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty"])
def test_corrupt_file_is_rejected_naming_the_file(saved, damage):
    _, path = saved
    data = path.read_bytes()
    path.write_bytes({"garbage": b"not a checkpoint at all" * 10, "truncated": data[: len(data) // 2],
                      "empty": b""}[damage])
    with pytest.raises(CheckpointError, match="could not be read") as e:
        load_checkpoint(path)
    assert str(path) in str(e.value)


def _rewrite(path, fn):
    obj = torch.load(path, weights_only=True)
    fn(obj)
    torch.save(obj, path)


def test_format_version_mismatch(saved):
    _, path = saved
    _rewrite(path, lambda o: o.update(format_version=99))
    with pytest.raises(CheckpointError, match="format_version 99") as e:
        load_checkpoint(path)
    assert str(path) in str(e.value)


def test_version_1_file_is_refused_with_what_to_do(saved):
    """Version 1 kept the database in the weights (db_keys / db_codes) and db_size in the config."""
    _, path = saved

    def to_v1(o):
        o.update(format_version=1, database=None)
        o["config"]["db_size"] = 4
        o["state_dict"]["db_keys"] = torch.zeros(4, 16)
        o["state_dict"]["db_codes"] = torch.zeros(4, 4)

    _rewrite(path, to_v1)
    with pytest.raises(CheckpointError, match="format_version 1, which this code no longer reads") as e:
        load_checkpoint(path)
    assert str(path) in str(e.value)
    assert "retrain" in str(e.value) and "convert" in str(e.value)


def test_config_key_mismatch_names_the_keys(saved):
    _, path = saved

    def change(o):
        o["config"]["extra_knob"] = 1
        del o["config"]["vit_depth"]

    _rewrite(path, change)
    with pytest.raises(CheckpointError, match=r"unknown \['extra_knob'\], missing \['vit_depth'\]"):
        load_checkpoint(path)


def test_weights_that_do_not_fit_the_config(saved):
    _, path = saved
    _rewrite(path, lambda o: o["config"].update(vit_dim=24, vit_heads=2))
    with pytest.raises(CheckpointError, match="weights do not match its config"):
        load_checkpoint(path)
    _rewrite(path, lambda o: o["config"].update(vit_dim=16) or o["state_dict"].pop("vit.pos"))
    with pytest.raises(CheckpointError, match="vit.pos"):
        load_checkpoint(path)


def test_missing_file_and_not_a_checkpoint(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "none.pt")
    torch.save({"a": 1}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a bevdiffloc checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


def test_bad_metadata_is_refused_at_save(tmp_path):
    model = BEVDiffLoc(tiny_config())
    with pytest.raises(CheckpointError, match="bounds"):
        save_checkpoint(tmp_path / "a.pt", model, pose_stats=PoseCodec([0, 0], [1, 1]),
                        map_info={"frame_id": "map", "bounds": [5, 0, 1, 1]})
    with pytest.raises(CheckpointError, match="std_xy"):
        save_checkpoint(tmp_path / "b.pt", model, pose_stats={"mean_xy": [0, 0], "std_xy": [0, 1]},
                        map_info={})
    with pytest.raises(CheckpointError, match="train_info"):
        save_checkpoint(tmp_path / "c.pt", model, pose_stats=PoseCodec([0, 0], [1, 1]), map_info={},
                        train_info={"opt": object()})
    assert not list(tmp_path.iterdir())


def test_config_dict_round_trip_and_validation():
    for name in ("paper", "small"):
        cfg = get_preset(name)
        assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert get_preset("small", num_rotations=1).num_rotations == 1
    with pytest.raises(ConfigError, match="unknown model preset"):
        get_preset("huge")
    with pytest.raises(ConfigError, match="vit_heads"):
        get_preset("small", vit_heads=5)
    d = get_preset("small").to_dict()
    d["bev"]["colour"] = 1
    with pytest.raises(ConfigError, match="colour"):
        ModelConfig.from_dict(d)
    old = {**get_preset("small").to_dict(), "db_size": 0}  # a version-1 key configures nothing now
    with pytest.raises(ConfigError, match=r"unknown \['db_size'\]"):
        ModelConfig.from_dict(old)


def test_preset_sizes():
    paper, small = get_preset("paper"), get_preset("small")
    assert paper.bev.size == 250 and small.bev.size == 126
    n = count_parameters(BEVDiffLoc(paper))
    print(f"paper preset: {n / 1e6:.2f} M parameters (reference implementation: 41.2 M)")
    assert 40.0e6 < n < 42.5e6
    assert 2.0e6 < count_parameters(BEVDiffLoc(small)) < 6.0e6

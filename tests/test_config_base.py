"""Training configs with ``base:``: one reader merges a file over its base; every shipped config loads."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from bevdiffloc_core.train.config import TrainError, load_config, merge_config, read_config
from bevdiffloc_core.train.config import read_yaml_with_base as read_yaml
from bevdiffloc_core.train.staged import load_staged_config

CONFIG = Path(__file__).resolve().parents[1] / "config"
SHIPPED = sorted([*CONFIG.glob("train_*.yaml"), *CONFIG.glob("finetune_*.yaml")])


def _write(path: Path, d: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(d))
    return path


def test_merge_merges_mappings_key_by_key_and_replaces_lists_and_scalars():
    base = {"a": 1, "m": {"x": 1, "y": [1, 2], "n": {"p": 1, "q": 2}}, "l": [1, 2, 3]}
    over = {"a": 2, "m": {"y": [9], "n": {"q": 3}, "z": None}, "l": [4]}
    assert merge_config(base, over) == {"a": 2, "m": {"x": 1, "y": [9], "n": {"p": 1, "q": 3}, "z": None},
                                        "l": [4]}
    assert base["m"]["n"] == {"p": 1, "q": 2}  # neither argument changed
    assert merge_config({"m": {"x": 1}}, {"m": 5}) == {"m": 5}  # a scalar replaces a mapping, and back
    assert merge_config({"m": 5}, {"m": {"x": 1}}) == {"m": {"x": 1}}


def test_a_derived_config_is_its_base_with_the_overrides_merged_in(tmp_path):
    base = {"recipe": "staged", "out_dir": "runs/a", "train_bags": ["b0", "b1"],
            "model": {"cnn_stem": 32, "cnn_widths": [32, 64]},
            "encoder": {"steps": 100, "lr": 1.0e-3, "seed": 0}}
    _write(tmp_path / "common" / "base.yaml", base)
    # the base path is relative to the deriving file's folder; bases chain
    _write(tmp_path / "runs" / "mid.yaml", {"base": "../common/base.yaml", "out_dir": "runs/b",
                                            "encoder": {"steps": 200}, "model": {"cnn_widths": [16]}})
    child = _write(tmp_path / "runs" / "child.yaml", {"base": "mid.yaml", "encoder": {"seed": 2},
                                                      "train_bags": ["b2"]})
    want = {"recipe": "staged", "out_dir": "runs/b", "train_bags": ["b2"],
            "model": {"cnn_stem": 32, "cnn_widths": [16]},
            "encoder": {"steps": 200, "lr": 1.0e-3, "seed": 2}}
    assert read_yaml(child) == want
    # --set overrides apply to the merged mapping; the typed config sees the merged values
    assert read_config(child, ["encoder.lr=5.0e-4"])["encoder"] == {"steps": 200, "lr": 5e-4, "seed": 2}
    cfg = load_staged_config(read_config(child))
    assert (cfg.encoder.steps, cfg.encoder.seed, cfg.model["cnn_widths"]) == (200, 2, [16])


def test_unknown_keys_are_refused_in_the_merged_config(tmp_path):
    _write(tmp_path / "base.yaml", {"epochs": 3, "augment": {"tau": 2.0}})
    typo = _write(tmp_path / "typo.yaml", {"base": "base.yaml", "epoch": 4})
    with pytest.raises(TrainError, match=r"unknown keys \['epoch'\]"):
        load_config(typo)
    assert load_config(_write(tmp_path / "ok.yaml", {"base": "base.yaml", "augment": {"stitch_prob": 0.1}})
                       ).augment.tau == 2.0
    _write(tmp_path / "sbase.yaml", {"recipe": "staged", "encodr": {"steps": 1}})
    with pytest.raises(ValueError, match=r"unknown keys \['encodr'\]"):
        load_staged_config(read_config(_write(tmp_path / "s.yaml", {"base": "sbase.yaml", "seed": 1})))


def test_a_cycle_of_bases_is_refused_naming_the_files(tmp_path):
    a = _write(tmp_path / "a.yaml", {"base": "b.yaml", "epochs": 1})
    _write(tmp_path / "b.yaml", {"base": "a.yaml", "epochs": 2})
    with pytest.raises(TrainError, match="cycle of bases") as info:
        read_yaml(a)
    assert "a.yaml" in str(info.value) and "b.yaml" in str(info.value)
    with pytest.raises(TrainError, match="cycle of bases"):
        read_config(_write(tmp_path / "self.yaml", {"base": "self.yaml"}))


def test_a_missing_or_malformed_base_is_refused_naming_both_files(tmp_path, capsys):
    from bevdiffloc_core.cli.train import main

    child = _write(tmp_path / "child.yaml", {"base": "absent.yaml", "epochs": 1})
    with pytest.raises(TrainError, match="not found") as info:
        read_config(child)
    assert "child.yaml" in str(info.value) and "absent.yaml" in str(info.value)
    assert main(["--config", str(child)]) == 2  # the train command reads through the same reader
    assert "its base absent.yaml" in capsys.readouterr().err
    with pytest.raises(TrainError, match="base must be a file name"):
        read_config(_write(tmp_path / "list.yaml", {"base": ["a.yaml"]}))
    (tmp_path / "notamap.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(TrainError, match="notamap.yaml must hold a mapping"):
        read_config(_write(tmp_path / "c2.yaml", {"base": "notamap.yaml"}))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_config_loads_through_the_one_reader_for_its_recipe(path):
    d = read_config(path)
    assert "base" not in d
    if d.get("recipe", "end_to_end") == "staged":
        if path.name == "train_real.yaml":  # the recipe for one's own recording takes --train-bags
            assert "train_bags" not in d
            d = read_config(path, ["train_bags=[data/real/drive]"])
        load_staged_config(d).model_config()
    else:
        load_config(path)


def test_the_shipped_chains_continue_the_previous_run():
    assert len(SHIPPED) >= 9
    staged = load_staged_config(read_config(CONFIG / "train_small.yaml"))
    assert staged.model_config().num_rotations == 1 and staged.bank.tuples_per_anchor == 4
    assert staged.denoiser["guide_k"] > 0
    first = load_staged_config(read_config(CONFIG / "train_small_cnn.yaml"))
    long = load_staged_config(read_config(CONFIG / "train_small_cnn_long.yaml"))
    third = load_staged_config(read_config(CONFIG / "train_small_cnn_long2.yaml"))
    # each command of the shipped model continues the previous one's encoder in a run folder of its own
    assert long.encoder.init_state == f"{first.out_dir}/encoder_state.pt"
    assert third.encoder.init_state == f"{long.out_dir}/encoder_state.pt"
    assert len({first.out_dir, long.out_dir, third.out_dir}) == 3
    assert len({first.encoder.seed, long.encoder.seed, third.encoder.seed}) == 3
    ft = load_staged_config(read_config(CONFIG / "finetune_staged_small.yaml"))
    assert ft.encoder.init_state == f"{staged.out_dir}/encoder_state.pt" and ft.out_dir != staged.out_dir
    e2e = load_config(CONFIG / "train_e2e_small.yaml")
    ft2 = load_config(CONFIG / "finetune_small.yaml")
    assert ft2.init_checkpoint and ft2.out_dir != e2e.out_dir and ft2.augment.clutter_prob > 0

"""bevdiffloc_core.params: the node's parameters, the parameter file and the tools' flags (one set of
names)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import pytest

from bevdiffloc_core.param_files import add_param_flags, load_params_file, main, params_from_args, params_yaml
from bevdiffloc_core.params import (
    DATABASE_SEARCH_CHOICES,
    DESCRIPTIONS,
    MODEL_POSE_CHOICES,
    OFFLINE_PARAMS,
    PARAMS,
    PRECISION_CHOICES,
    QOS_CHOICES,
    QUERY_TURNS_CHOICES,
    READ_ONLY,
    LocalizerParams,
    ParamError,
    checkpoint_path,
    default_of,
)

ROOT = Path(__file__).resolve().parents[1]


def test_default_parameters_are_valid_and_documented():
    p = LocalizerParams()
    p.validate()
    got = (p.input_topic, p.output_topic, p.map_frame, p.steps, p.num_samples, p.tuple_spacing, p.device)
    assert got == ("points", "pose", "map", 2, 8, 0.2, "cpu")
    assert p.qos == "sensor_data" and p.base_to_sensor == [0.0] * 6
    import yaml

    shipped = yaml.safe_load((ROOT / "config" / "localizer.yaml").read_text())["/**"]["ros__parameters"]
    assert shipped == p.to_dict()  # the YAML example lists every parameter with its default


@pytest.mark.parametrize(
    "change, name",
    [({"steps": 0}, "steps"), ({"num_samples": -1}, "num_samples"), ({"tuple_spacing": 0.0}, "tuple_spacing"),
     ({"tuple_tolerance": 0.3}, "tuple_tolerance"), ({"qos": "fast"}, "qos"), ({"device": "tpu"}, "device"),
     ({"base_to_sensor": [0.0] * 5}, "base_to_sensor"),
     ({"base_to_sensor": [math.nan] * 6}, "base_to_sensor"),
     ({"confidence_threshold": 1.5}, "confidence_threshold"), ({"max_points": 10}, "max_points"),
     ({"input_topic": ""}, "input_topic"), ({"flag_covariance_scale": 0.5}, "flag_covariance_scale"),
     ({"precision": "int8"}, "precision"), ({"seed": -2}, "seed"), ({"steps": True}, "steps")],
)
def test_invalid_parameters_are_rejected_naming_the_parameter(change, name):
    with pytest.raises(ParamError, match=f"parameter {name} "):
        LocalizerParams().replace(**change)


def test_unknown_parameter_is_rejected():
    with pytest.raises(ParamError, match="unknown parameter"):
        LocalizerParams().replace(stepz=3)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tool")
    add_param_flags(p)
    return p


def test_the_shipped_file_loads_to_the_defaults():
    values = load_params_file(ROOT / "config" / "localizer.yaml")
    assert set(values) == set(LocalizerParams.names())
    assert LocalizerParams(**values) == LocalizerParams()


def test_flags_override_the_file_which_overrides_the_defaults(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("/**:\n  ros__parameters:\n    num_samples: 16\n    steps: 4\n"
                 "    base_to_sensor: [0.5, 0.0, 1.8, 0.0, 0.0, 0.1]\n"
                 "localizer:\n  ros__parameters:\n    seed: 7\n"
                 "other_node:\n  ros__parameters:\n    seed: 99\n")
    args = _parser().parse_args(["--params-file", str(f), "--steps", "6", "--tuple-spacing-frames", "2"])
    p = params_from_args(args)
    assert (p.num_samples, p.steps, p.seed, p.tuple_spacing_frames) == (16, 6, 7, 2)
    assert p.base_to_sensor == [0.5, 0.0, 1.8, 0.0, 0.0, 0.1]
    assert p.min_points == LocalizerParams().min_points
    flags = _parser().parse_args(["--base-to-sensor", "1", "2", "3", "0", "0", "0"])
    assert params_from_args(flags).base_to_sensor == [1.0, 2.0, 3.0, 0.0, 0.0, 0.0]


def test_every_flag_is_named_after_its_parameter():
    args = _parser().parse_args([])
    assert all(hasattr(args, name) for name in OFFLINE_PARAMS)
    assert params_from_args(args) == LocalizerParams()
    with pytest.raises(SystemExit):
        _parser().parse_args(["--samples", "8"])  # the old name is gone: --num-samples


@pytest.mark.parametrize("text, match", [
    ("/**:\n  ros__parameters:\n    tuple_spacing: 1\n", "tuple_spacing .*write 1.0"),
    ("/**:\n  ros__parameters:\n    stepz: 3\n", "unknown parameter stepz"),
    ("/**:\n  ros__parameters:\n    steps: 2.5\n", "parameter steps"),
    ("/**:\n  ros__parameters:\n    base_to_sensor: [0, 0, 0, 0, 0, 0]\n", "base_to_sensor"),
    ("/**:\n  parameters: {}\n", "ros__parameters"),
    ("- 1\n- 2\n", "not a mapping"),
])
def test_bad_files_name_the_file_and_the_parameter(tmp_path, text, match):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ParamError, match=match) as info:
        load_params_file(f)
    assert str(f) in str(info.value)


def test_missing_file_and_invalid_flag_value_are_param_errors(tmp_path):
    with pytest.raises(ParamError, match="cannot read parameter file"):
        load_params_file(tmp_path / "absent.yaml")
    with pytest.raises(ParamError, match="parameter num_samples"):
        params_from_args(_parser().parse_args(["--num-samples", "0"]))


def test_no_checkpoint_means_the_shipped_model():
    from bevdiffloc_core.checkpoint import DEFAULT_CHECKPOINT

    assert checkpoint_path("") == checkpoint_path(None) == Path(DEFAULT_CHECKPOINT)
    assert checkpoint_path("runs/x/model.pt") == Path("runs/x/model.pt")


def test_the_committed_parameter_file_is_the_generated_one():
    committed = (ROOT / "config" / "localizer.yaml").read_text(encoding="utf-8")
    assert committed == params_yaml(), (
        "config/localizer.yaml is not what PARAMS in bevdiffloc_core/params.py gives (a parameter, default "
        "or doc changed); regenerate it: "
        "python -m bevdiffloc_core.param_files --write-yaml config/localizer.yaml")


def test_write_yaml_and_check(tmp_path, capsys):
    out = tmp_path / "localizer.yaml"
    assert main(["--write-yaml", str(out)]) == 0
    assert out.read_text(encoding="utf-8") == params_yaml()
    assert load_params_file(out) == LocalizerParams().to_dict()
    assert main(["--write-yaml", str(out), "--check"]) == 0
    out.write_text(params_yaml().replace("    steps: 2 ", "    steps: 3 "), encoding="utf-8")
    assert main(["--write-yaml", str(out), "--check"]) == 1
    assert f"--write-yaml {out}" in capsys.readouterr().err


def test_everything_is_derived_from_the_one_table():
    names = [p.name for p in PARAMS]
    assert LocalizerParams.names() == names == list(DESCRIPTIONS)
    assert all(p.doc and "\n" not in p.doc for p in PARAMS)
    assert READ_ONLY == {p.name for p in PARAMS if p.read_only} and "device" in READ_ONLY
    assert OFFLINE_PARAMS == tuple(p.name for p in PARAMS if p.offline) and "qos" not in OFFLINE_PARAMS
    assert (QOS_CHOICES, PRECISION_CHOICES, MODEL_POSE_CHOICES) == (
        ("sensor_data", "reliable"), ("float32", "bfloat16"), ("fused", "denoiser", "lookup"))
    assert (DATABASE_SEARCH_CHOICES, QUERY_TURNS_CHOICES) == (("coarse", "exact", "ivf"), (1, 4))
    p = LocalizerParams()
    assert all(default_of(n) == getattr(p, n) and type(default_of(n)) is type(getattr(p, n)) for n in names)
    default_of("base_to_sensor").append(1.0)  # a fresh list: the default is unchanged
    assert default_of("base_to_sensor") == [0.0] * 6 == LocalizerParams().base_to_sensor
    with pytest.raises(ParamError, match="unknown parameter stepz"):
        default_of("stepz")


@pytest.mark.parametrize("change, message", [
    ({"database_search": "fast"}, "must be one of coarse, exact, ivf"),
    ({"query_turns": 2}, "must be 1 or 4"),
    ({"model_pose": "best"}, "must be one of fused, denoiser, lookup"),
    ({"early_accept_ratio": 0.0}, r"must be in \(0, 1\]"),
    ({"tuple_tolerance": 0.0}, "must be a finite number > 0"),
    ({"tuple_fallback_tolerance": 0.01}, r"must be 0 \(off\) or in \[tuple_tolerance"),
    ({"warmup": 1}, "must be true or false"),
    ({"model_covariance_floor": 0.5}, r"must be 2 finite numbers > 0 \[xy, yaw\]"),
    ({"map": None}, r"must be a string \(.*none = no map\)"),
])
def test_rules_from_the_table_say_what_is_allowed(change, message):
    name = next(iter(change))
    with pytest.raises(ParamError, match=f"parameter {name} = .* is invalid: {message}"):
        LocalizerParams().replace(**change)

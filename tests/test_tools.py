"""Report tools (tools/): each run on a tiny synthetic benchmark and a tiny trained model."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest
import torch
from matplotlib import pyplot as plt
from test_trainer import TINY_MODEL

from bevdiffloc_core.bags import BagReader
from bevdiffloc_core.bev import voxel_centres
from bevdiffloc_core.cli import make_benchmark
from bevdiffloc_core.evaluate import write_frame_csv
from bevdiffloc_core.sim.benchmark import SequenceSimulator, make_protocol, read_manifest
from bevdiffloc_core.sim.town import build_town
from bevdiffloc_core.train.e2e.log import LOG_FIELDS
from bevdiffloc_core.train.e2e.state import STATE_FILE, load_with_aux_head
from bevdiffloc_core.train.e2e.trainer import TrainConfig, Trainer, TrainError
from tools import diagnose_features, direction_split, nuisance_probe, plot_chain

FRAMES = 9  # per sequence: tuples (i-4, i-2, i) for i = 4..8
NUMBER = r"(-?\d+\.\d)"


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("tools") / "synth"
    assert make_benchmark.main(["--out", str(out), "--town-size", "200", "--length", "150", "--max-frames",
                                str(FRAMES), "--n-train", "1", "--n-test", "1", "--vehicles", "1",
                                "--min-opposite", "0", "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def run(bench):
    """A one-step training run with the auxiliary head on train_00: its out_dir."""
    out = bench.parent / "run"
    cfg = {"train_bags": [str(bench / "train_00")], "out_dir": str(out),
           "cache_dir": str(bench.parent / "cache"), "model": TINY_MODEL, "epochs": 1, "batch_size": 4,
           "warmup_epochs": 0, "val_every": 0, "threads": 1, "progress": False, "tensorboard": False,
           "aux_pose_weight": 1.0, "augment": {"enabled": False}}
    Trainer(TrainConfig.from_dict(cfg)).fit()
    return out


def _args(run) -> list[str]:
    return ["--state", str(run / STATE_FILE), "--checkpoint", str(run / "model.pt")]


def test_load_with_aux_head_gives_the_state_weights_and_refuses_a_state_without_head(run, tmp_path):
    model, meta, aux, state = load_with_aux_head(run / "model.pt", run / STATE_FILE)
    for k, v in model.state_dict().items():
        assert torch.equal(v, state["model"][k]), k
    assert set(aux.state_dict()) == {"0.weight", "0.bias", "2.weight", "2.bias"}
    assert aux(torch.zeros(1, model.config.feature_dim)).shape == (1, model.config.pose_dim)
    headless = {**state, "aux_head": {}}
    torch.save(headless, tmp_path / "s.pt")
    with pytest.raises(TrainError, match="no auxiliary pose head"):
        load_with_aux_head(run / "model.pt", tmp_path / "s.pt")
    with pytest.raises(TrainError, match="not a bevdiffloc training state"):
        load_with_aux_head(run / "model.pt", run / "model.pt")


def test_diagnose_features_scores_head_diffusion_and_the_retrained_denoiser(run, bench, capsys):
    argv = _args(run) + ["--train-bags", str(bench / "train_00"), "--test-bags", str(bench / "test_00"),
                         "--cache-dir", str(bench.parent / "cache"), "--steps", "2",
                         "--report-every", "1", "--train-every", "1", "--test-every", "1"]
    assert diagnose_features.main(argv) == 0
    out = capsys.readouterr().out
    assert "state after epoch 1" in out
    assert re.search(rf"encoded {2 * FRAMES} frames", out)
    for what in ("training frames", "test frames"):
        pattern = rf"auxiliary head, {what}: +median {NUMBER} m, mean {NUMBER} m, within 2 m {NUMBER} %"
        m = re.search(pattern, out)
        assert m and all(float(v) >= 0 for v in m.groups()), out
    line = rf"median e_t {NUMBER} m, mean {NUMBER} m, SR {NUMBER} %, median e_y {NUMBER} deg"
    assert len(re.findall(line, out)) == 2 + 2 * 2  # model on train / test, then twice retrained
    assert "denoiser alone, step 1 " in out and "denoiser alone, step 2 " in out


def test_diagnose_features_names_a_state_without_auxiliary_head(run, bench, tmp_path, capsys):
    state = torch.load(run / STATE_FILE, weights_only=True)
    torch.save({**state, "aux_head": {}}, tmp_path / "s.pt")
    argv = ["--state", str(tmp_path / "s.pt"), "--checkpoint", str(run / "model.pt"), "--train-bags", "x",
            "--test-bags", "y", "--cache-dir", str(tmp_path)]
    assert diagnose_features.main(argv) == 2
    assert "aux_pose_weight > 0" in capsys.readouterr().err


def test_tuples_are_past_only_and_match_the_training_layout():
    class Seq:
        valid = np.ones(7, dtype=bool)
        pose2d = np.column_stack([np.arange(7.0), np.zeros(7), np.zeros(7)])

    class Codec:
        def encode(self, p):
            return np.concatenate([p[..., :2], np.cos(p[..., 2:]), np.sin(p[..., 2:])], axis=-1)

    feats = torch.arange(7.0)[:, None].repeat(1, 2)
    f, x, g = diagnose_features.tuples([(Seq(), feats)], Codec())
    assert f.shape == (3, 3, 2) and x.shape == (3, 3, 4)
    np.testing.assert_array_equal(g[:, :, 0], [[0, 2, 4], [1, 3, 5], [2, 4, 6]])  # oldest -> newest
    np.testing.assert_array_equal(f[:, :, 0].numpy(), g[:, :, 0])


def test_nuisance_probe_as_trained_views_are_the_bag_scans_and_all_conditions_are_scored(run, bench, capsys):
    cfg, _ = read_manifest(bench / "benchmark.json")
    _, seqs = make_protocol(cfg)
    town = build_town(replace(cfg.town, seed=cfg.seed))
    sim = SequenceSimulator(town, seqs[0], cfg)
    make = nuisance_probe.conditions(sim, town.day(97, n_frames=FRAMES, n_vehicles=1))["as trained"]
    with BagReader(bench / "train_00") as r:
        frame = list(r)[5]
    obs, T = make(5)
    scan = sim.lidar.scan(obs, T, np.random.default_rng([cfg.seed, 300, seqs[0].day, 5]))
    np.testing.assert_allclose(voxel_centres(scan.points, leaf=0.4, half_size=50.0), frame.points, atol=1e-6)
    np.testing.assert_allclose(T, frame.pose, atol=1e-9)
    manifest = str(bench / "benchmark.json")
    assert nuisance_probe.main(_args(run) + ["--benchmark", manifest, "--every", "4"]) == 0
    out = capsys.readouterr().out
    assert "train_00: 2 tuples, state after epoch 1" in out
    rows = re.findall(rf"^\| ([a-z0-9 +\-]+) \| {NUMBER} \| {NUMBER} \| {NUMBER} \| {NUMBER} \|", out, re.M)
    assert [r[0] for r in rows] == ["as trained", "new day", "no vehicles", "lane +1 m", "lane -1 m",
                                    "turned 180"]
    assert nuisance_probe.main(_args(run) + ["--benchmark", manifest, "--sequence", "train_09"]) == 2
    assert "no sequence 'train_09'" in capsys.readouterr().err


def test_shifted_moves_left_and_turns_around():
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 0.5]
    left = nuisance_probe.shifted(T, dy=1.0)
    np.testing.assert_allclose(left[:3, 3], [1.0, 3.0, 0.5])
    back = nuisance_probe.shifted(T, turn=True)
    np.testing.assert_allclose(back[:3, 0], [-1.0, 0.0, 0.0])
    assert np.isclose(np.linalg.det(back[:3, :3]), 1.0)  # still a rotation


def test_direction_split_row_and_main(bench, tmp_path, capsys):
    flags = {"test_00": np.array([False, False, True, True])}
    rows = [{"sequence": "test_00", "index": k, "e_t": t, "e_y_deg": y}
            for k, (t, y) in enumerate([(1.0, 1.0), (3.0, 1.0), (1.0, 10.0), (50.0, 1.0)])]
    csv_path = write_frame_csv(tmp_path / "frames.csv", rows)
    assert direction_split.split_rows(csv_path, flags) == (
        "| frames.csv | 4 | 50.0 % | 50.0 / 0.0 | 2.0 / 25.5 | 1.0 / 5.5 | 100.0 / 50.0 | 100.0 / 50.0 |")
    with pytest.raises(ValueError, match="not a test frame"):
        direction_split.split_rows(csv_path, {"test_00": np.zeros(2, dtype=bool)})
    # end to end on the tiny benchmark: its protocol's flags for test_00
    real = direction_split.protocol_flags(bench / "benchmark.json")
    assert set(real) == {"test_00"} and len(real["test_00"]) == FRAMES
    assert direction_split.main(["--benchmark", str(bench / "benchmark.json"), str(csv_path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("| per-frame file |") and out[2].startswith("| frames.csv | 4 | ")
    assert direction_split.main(["--benchmark", str(tmp_path / "none.json"), str(csv_path)]) == 2
    assert "benchmark manifest" in capsys.readouterr().err


def _log(path, steps, loss0):
    rows = [{"epoch": e, "step": 5, "global_step": s, "lr": 1e-4, "loss": loss0 / e,
             "val_mean_t": 40.0 / e if e % 2 == 0 else "", "val_median_t": 30.0 / e if e % 2 == 0 else ""}
            for e, s in enumerate(steps, start=1)]
    with path.open("w") as f:
        f.write(",".join(LOG_FIELDS) + "\n")
        for r in rows:
            f.write(",".join(str(r.get(k, "")) for k in LOG_FIELDS) + "\n")
    return path


def test_plot_chain_offsets_and_figure(tmp_path, capsys):
    main_log = _log(tmp_path / "main.csv", [5, 10], 2.0)
    ft = _log(tmp_path / "ft.csv", [3, 6], 1.0)
    ctrl = _log(tmp_path / "ctrl.csv", [3, 6], 1.1)
    ft2 = _log(tmp_path / "ft2.csv", [4], 0.5)
    curves = [plot_chain.Curve("main", plot_chain.read_log(main_log)),
              plot_chain.Curve("ft", plot_chain.read_log(ft)),
              plot_chain.Curve("ctrl", plot_chain.read_log(ctrl), control=True),
              plot_chain.Curve("ft2", plot_chain.read_log(ft2))]
    assert plot_chain.chain_offsets(curves) == [0, 10, 10, 16]
    assert plot_chain.column(curves[0].rows, "val_mean_t", 100) == ([110], [20.0])
    out = tmp_path / "fig" / "chain.png"
    argv = ["--out", str(out), "--run", f"main={main_log}", "--run", f"ft={ft}", "--control", f"ctrl={ctrl}",
            "--run", f"missing={tmp_path / 'none.csv'}", "--run", f"ft2={ft2}"]
    assert plot_chain.main(argv) == 0
    assert "'missing' left out" in capsys.readouterr().err
    img = plt.imread(out)
    assert img.shape[0] > 500 and img.shape[1] > 500
    assert plot_chain.main(["--out", str(tmp_path / "x.png"), "--run", f"a={tmp_path / 'none.csv'}"]) == 2
    with pytest.raises(SystemExit):
        plot_chain.main(["--out", str(out), "--run", "no-label-here"])

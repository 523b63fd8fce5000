"""One bag -> one resumable output folder (``bag_to_poses``): poses bag, TUM, CSV, summary, evaluation.

:func:`process_bag` runs a bag through ``batch.localize_frames`` and writes ``out_root/<bag name>/``
inside a hidden ``out_root/.<bag name>.partial/`` that is renamed when complete, so an interrupted
run leaves nothing that looks complete, and a rerun redoes exactly the bags that are not complete
(a complete output with the same settings is kept).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bevdiffloc_core.batch import BatchError, BatchOptions, localize_frames
from bevdiffloc_core.localizer import Localizer, Result
from bevdiffloc_core.params import OFFLINE_PARAMS
from bevdiffloc_core.writers import CsvWriter, PoseBagWriter, TumWriter

__all__ = ["BagSummary", "output_name", "check_map_compatible", "process_bag"]

#: Settings that do not change a pose (tested), only the speed: a complete output made with other
#: values of these is still the same output.
SPEED_ONLY = ("batch_size", "encode_batch_size", "pipelined", "threads", "device")


@dataclass
class BagSummary:
    """Counts and settings of one processed bag (also written as ``summary.json``).

    ``failed``: scans without a pose by reason (``localizer.REASONS``); ``options``: the
    scheduling; ``params``: the localizer parameters used (``params.OFFLINE_PARAMS``).
    """

    bag: str
    output: str
    points_topic: str | None
    scans: int = 0
    posed: int = 0
    failed: dict[str, int] = field(default_factory=dict)
    with_gt: bool = False
    metrics: dict[str, Any] | None = None
    options: dict[str, Any] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)
    checkpoint: str | None = None
    skipped: bool = False

    def line(self) -> str:
        """One human-readable line: scans, poses, failures by reason."""
        fails = ", ".join(f"{k} {v}" for k, v in sorted(self.failed.items())) or "none"
        state = " (already complete, skipped)" if self.skipped else ""
        return (f"{self.bag}: {self.scans} scans, {self.posed} poses, {sum(self.failed.values())} without "
                f"[{fails}] -> {self.output}{state}")

    def count(self, result: Result) -> None:
        self.scans += 1
        if result.ok:
            self.posed += 1
        else:
            self.failed[result.reason] = self.failed.get(result.reason, 0) + 1


def output_name(bag: str | Path) -> str:
    """Output directory name of a bag: the rosbag2 directory's name, or a bag file's stem."""
    p = Path(bag)
    return p.name if p.is_dir() else p.stem


def check_map_compatible(model_map: dict | None, bag_map: dict | None, checkpoint: str, bag: str) -> None:
    """Raise :class:`~bevdiffloc_core.batch.BatchError` when the checkpoint's map and the bag's differ.

    Compared where both sides state them: ``dataset``, and the map origin in the dataset's global
    frame (checkpoint ``origin`` or ``map_origin``, bag ``map_origin``; equal within 1 m in x, y). A
    model regresses poses in the frame of the map it was trained on, so another map gives wrong poses.
    """
    model_map, bag_map = model_map or {}, bag_map or {}
    problems = []
    if model_map.get("dataset") and bag_map.get("dataset") and model_map["dataset"] != bag_map["dataset"]:
        problems.append(f"dataset {model_map['dataset']!r} (model) vs {bag_map['dataset']!r} (bag)")
    mo = model_map.get("map_origin", model_map.get("origin"))
    bo = bag_map.get("map_origin")
    if mo is not None and bo is not None:
        mo = json.loads(mo) if isinstance(mo, str) else mo
        bo = json.loads(bo) if isinstance(bo, str) else bo
        if np.linalg.norm(np.asarray(mo, dtype=float)[:2] - np.asarray(bo, dtype=float)[:2]) > 1.0:
            problems.append(f"map origin {list(mo)} (model) vs {list(bo)} (bag)")
    if problems:
        raise BatchError(
            f"checkpoint {checkpoint} was trained on another map than bag {bag}: {'; '.join(problems)}. "
            "Fix: pass --checkpoint with a model trained on this bag's map."
        )


def _metrics_and_figures(results: Sequence[Result], out: Path, name: str, failed: int) -> dict[str, Any]:
    """Evaluation table and figures of the posed scans with ground truth, by ``evaluate``'s code.

    Base-frame poses against base-frame ground truth, with the model's covariance (not inflated).
    Writes ``evaluation.md``, ``trajectory_success.png`` (Fig. 3 style), ``trajectory_yaw_error.png``
    (Fig. 4 style) and ``error_cdf.png`` into ``out``; scans without a pose are counted under the table.
    """
    from bevdiffloc_core import evaluate

    pred = np.stack([r.pose for r in results]).astype(np.float64)
    gt = np.stack([r.gt for r in results])
    cov = np.stack([r.cov3 for r in results])
    e_t, e_y = evaluate.pose_errors(pred, gt)
    summary = evaluate.summarise(e_t, e_y, inside95=evaluate.inside_ellipse(pred, gt, cov))
    text = (evaluate.markdown_table({"BEVDiffLoc": {name: summary}}, overall=False) + "\n"
            + evaluate.detail_table({name: summary})
            + f"\n{summary.frames} scans with a pose and ground truth; {failed} scans without a pose "
            "(see poses.csv, column reason) are not in the metrics.\n")
    (out / "evaluation.md").write_text(text, encoding="utf-8")
    evaluate.plot_trajectory(out / "trajectory_success.png", gt, pred, e_t, e_y, mode="success", title=name)
    evaluate.plot_trajectory(out / "trajectory_yaw_error.png", gt, pred, e_t, e_y, mode="yaw", title=name)
    evaluate.plot_cdf(out / "error_cdf.png", {name: (e_t, e_y)}, title=name)
    return summary.to_dict()


def _settings(localizer: Localizer, pose_topic: str, points_topic: str | None,
              checkpoint: str | None) -> dict:
    """What decides the poses of an output folder (compared on a rerun)."""
    params = localizer.params.to_dict()
    settings = {k: params[k] for k in OFFLINE_PARAMS if k not in SPEED_ONLY}
    settings.update(pose_topic=pose_topic, points_topic=points_topic, checkpoint=checkpoint)
    if checkpoint is not None and Path(checkpoint).is_file():  # a retrained model at the same path
        settings["checkpoint_sha256"] = _sha256(Path(checkpoint))
    return settings


def process_bag(localizer: Localizer, bag: str | Path, out_root: str | Path,
                options: BatchOptions | None = None, *, points_topic: str | None = None,
                pose_topic: str = "/pose", checkpoint: str | None = None, overwrite: bool = False,
                progress: bool = True) -> BagSummary:
    """Localise every scan of one bag and write ``out_root/<bag name>/``.

    Contents: ``poses/`` (rosbag2 MCAP bag, PoseWithCovarianceStamped on ``pose_topic`` in the
    ``map_frame`` parameter's frame), ``poses.tum``, ``poses.csv`` (one row per scan),
    ``summary.json``; with ground truth also ``evaluation.md``, ``trajectory_success.png``,
    ``trajectory_yaw_error.png``, ``error_cdf.png``. A complete output with the same settings
    (localizer parameters, topics, checkpoint path and SHA-256) is kept (``skipped``); with other
    settings it is an error unless ``overwrite``. A left-over ``.partial`` folder is removed.

    Raises:
        BagError: the bag cannot be read (from ``bags.BagReader``).
        BatchError: output conflict or the checkpoint's map differs from the bag's.
    """
    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.progress import progress as progress_bar

    opt = options or BatchOptions()
    bag, out_root = Path(bag), Path(out_root)
    name = output_name(bag)
    final, partial = out_root / name, out_root / f".{name}.partial"
    settings = _settings(localizer, pose_topic, points_topic, checkpoint)
    if final.exists():
        old = _read_summary(final)
        same = old is not None and old.get("settings") == settings and old.get("bag") == str(bag)
        if same and not overwrite:
            summary = BagSummary(**{k: v for k, v in old.items() if k in BagSummary.__dataclass_fields__})
            summary.skipped = True
            return summary
        if not overwrite:
            raise BatchError(f"output {final} exists from another run (different bag or settings). "
                             "Fix: pass --overwrite, or choose another --out directory.")
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    try:
        with BagReader(bag, points_topic=points_topic) as reader:
            check_map_compatible(localizer.model.map_info, reader.map_info,
                                 str(checkpoint), str(bag))
            with_gt = len(reader.ground_truth_stamps) > 0
            summary = BagSummary(bag=str(bag), output=str(final), points_topic=reader.points_topic,
                                 with_gt=with_gt, options=asdict(opt), checkpoint=checkpoint,
                                 params={k: settings[k] for k in settings if k in OFFLINE_PARAMS})
            keep: list[Result] = []
            bar = progress_bar(reader, total=len(reader), desc=name, unit="scan", disable=not progress)
            pose_bag = PoseBagWriter(partial / "poses", frame_id=localizer.params.map_frame, topic=pose_topic,
                                     map_info=reader.map_info)
            with (pose_bag as bag_w, TumWriter(partial / "poses.tum") as tum_w,
                  CsvWriter(partial / "poses.csv", with_gt=with_gt) as csv_w):
                for result in localize_frames(localizer, bar, opt):
                    for w in (bag_w, tum_w, csv_w):
                        w.write(result)
                    summary.count(result)
                    if with_gt and result.ok and result.gt is not None:
                        keep.append(result)
            bar.close()
        if summary.scans != len(reader):
            raise BatchError(f"bag {bag}: read {summary.scans} scans but its index lists {len(reader)} "
                             "(the bag is truncated or corrupt). Fix: re-record or repair the bag.")
        if keep:
            summary.metrics = _metrics_and_figures(keep, partial, name, summary.scans - summary.posed)
        record = asdict(summary)
        record["settings"] = settings
        (partial / "summary.json").write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
        _replace(partial, final, out_root / f".{name}.old")
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return summary


def _replace(partial: Path, final: Path, trash: Path) -> None:
    """Move ``partial`` to ``final``; an existing ``final`` is moved aside first, so the swap is quick."""
    if final.exists():
        if trash.exists():
            shutil.rmtree(trash)
        os.replace(final, trash)
        shutil.rmtree(trash)
    os.replace(partial, final)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_summary(final: Path) -> dict | None:
    try:
        return json.loads((final / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None

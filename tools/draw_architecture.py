"""The scan path as a picture: ``docs/scan_path.svg``, the figure of docs/ARCHITECTURE.md.

    python -m tools.draw_architecture                # writes docs/scan_path.svg
    python -m tools.draw_architecture --out FILE     # anywhere else (.svg; .png for a preview)

One box per stage a scan goes through, each naming its module and class; the arrows say what passes
between them. The node's two threads (prepare | finish) are the two columns; the offline batch path
(``batch.localize_frames``) calls the same pieces, which the colours tie together. Matplotlib draws
it with text kept as text, a fixed hash salt and no date, so the same code writes the same file
(``tests/test_architecture.py`` compares it with the committed one). Edit the boxes below when a stage
moves, then rerun the command.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import matplotlib
from matplotlib.figure import Figure
from matplotlib.patches import FancyBboxPatch

__all__ = ["DEFAULT_OUT", "draw", "main"]

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "docs" / "scan_path.svg"

W, H = 1200.0, 1008.0  # points (the figure is W/72 x H/72 inches, one data unit = one point)
RC = {
    "svg.fonttype": "none",  # text stays text: searchable, small, the same on every machine
    "svg.hashsalt": "bevdiffloc",  # clip-path ids from a fixed salt, not a random one
    "font.family": "DejaVu Sans",  # both fonts ship with matplotlib: the layout needs no system font
    "font.monospace": ["DejaVu Sans Mono"],
    "text.usetex": False,
}
METADATA = {"Date": None, "Creator": "python -m tools.draw_architecture"}

# one colour per stage; the offline chips reuse them
NODE, CORE, INPUT, MODEL, TUPLES, MAP, OUTPUT = (
    "#dbe9f6", "#eeeeee", "#fff2c2", "#dcefd6", "#fde0c5", "#e6dcf2", "#f8d7da")
EDGE, GREY = "#444444", "#666666"
TITLE, MONO, BODY = 11.5, 9.4, 9.4
LINE = 13.0  # points between body lines


@dataclass(frozen=True)
class Box:
    """A drawn box: left, top, width, height (points, y down from the top of the figure)."""

    x: float
    y: float
    w: float
    h: float

    @property
    def right(self) -> float:
        return self.x + self.w

    @property
    def bottom(self) -> float:
        return self.y + self.h

    @property
    def cx(self) -> float:
        return self.x + self.w / 2

    @property
    def cy(self) -> float:
        return self.y + self.h / 2


class Canvas:
    """A figure in points with y going down, and the few shapes the picture is made of."""

    def __init__(self) -> None:
        self.fig = Figure(figsize=(W / 72, H / 72))
        self.ax = self.fig.add_axes((0, 0, 1, 1))
        self.ax.set_xlim(0, W)
        self.ax.set_ylim(H, 0)
        self.ax.set_axis_off()

    def text(self, x, y, s, size=BODY, mono=False, bold=False, color="black", ha="left", va="baseline",
             rotation=0, italic=False):
        self.ax.text(x, y, s, fontsize=size, family="monospace" if mono else "sans-serif",
                     weight="bold" if bold else "normal", style="italic" if italic else "normal",
                     color=color, ha=ha, va=va, rotation=rotation, parse_math=False)

    def frame(self, x, y, w, h, label, color):
        """A container with its label in the top-left corner."""
        self.ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0,rounding_size=10",
                                         facecolor=color, edgecolor=GREY, linewidth=1.0, zorder=0))
        self.text(x + 12, y + 17, label, size=TITLE, bold=True, color="#333333")

    def box(self, x, y, w, title, module, lines=(), color=CORE, dashed=False) -> Box:
        """A stage: ``title`` (bold), ``module`` (monospace: its file and class), then body lines;
        the height follows from the lines."""
        height = 10 + 14 + (LINE if module else 0) + LINE * len(lines) + 6
        self.ax.add_patch(FancyBboxPatch((x, y), w, height, boxstyle="round,pad=0,rounding_size=6",
                                         facecolor=color, edgecolor=EDGE, linewidth=1.2,
                                         linestyle=(0, (4, 2.5)) if dashed else "solid", zorder=1))
        ty = y + 18
        self.text(x + 9, ty, title, size=TITLE, bold=True)
        if module:
            ty += LINE + 1
            self.text(x + 9, ty, module, size=MONO, mono=True, color="#1f3f73")
        for line in lines:
            ty += LINE
            self.text(x + 9, ty, line, size=BODY)
        return Box(x, y, w, height)

    def arrow(self, points, label="", at=None, dashed=False, ha="left", color=EDGE):
        """A polyline through ``points`` ending in an arrowhead; ``label`` at ``at`` (x, y)."""
        style = (0, (4, 3)) if dashed else "solid"
        xs, ys = zip(*points, strict=True)
        if len(points) > 2:
            self.ax.plot(xs[:-1], ys[:-1], color=color, linewidth=1.3, linestyle=style, zorder=2,
                         solid_capstyle="butt")
        self.ax.annotate("", xy=points[-1], xytext=points[-2], zorder=2,
                         arrowprops={"arrowstyle": "-|>,head_length=0.55,head_width=0.3", "color": color,
                                     "linewidth": 1.3, "linestyle": style, "shrinkA": 0, "shrinkB": 0})
        if label:
            x, y = at if at is not None else ((xs[-2] + xs[-1]) / 2 + 8, (ys[-2] + ys[-1]) / 2 + 3)
            self.text(x, y, label, size=BODY, color="#222222", ha=ha, italic=True)

    def chip(self, x, y, w, h, top, bottom, color):
        """A small box of two centred lines (the offline path's calls)."""
        self.ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0,rounding_size=5",
                                         facecolor=color, edgecolor=EDGE, linewidth=1.0, zorder=1))
        self.text(x + w / 2, y + 15, top, size=MONO, mono=True, bold=True, ha="center")
        self.text(x + w / 2, y + 29, bottom, size=BODY, ha="center")


def draw() -> Figure:
    """The picture (see the module docstring); :func:`main` draws it under the fixed style ``RC``."""
    c = Canvas()
    L, R, CW = 35.0, 640.0, 525.0  # the prepare column, the finish column, their width
    gx = (L + CW + R) / 2  # the gutter between them
    note = {"size": BODY, "italic": True, "color": "#333333"}
    head = {"size": TITLE, "bold": True, "color": "#1f3f73"}

    c.text(15, 27, "The scan path: one scan from the points topic to the pose topic", size=16, bold=True)
    c.text(15, 45, "Each box: a stage, its module and class. Arrows: what passes. Columns: the node's two "
           "threads. Dashed: with a map only (map: none skips it). Colours: the stage, in the offline "
           "path too.", size=BODY, color="#333333")
    worker, den = _node(c, L, R, CW, gx)
    _core(c, L, R, CW, gx, worker, den, note, head)
    _offline(c, L, R + CW)
    return c.fig


def _node(c: Canvas, L: float, R: float, CW: float, gx: float) -> tuple[Box, Box]:
    """The ROS layer: subscription, queue, the two threads (returned), the publishers."""
    c.frame(15, 58, W - 30, 212, "ROS layer: bevdiffloc_ros/localizer.py, LocalizerNode", "#f5f9fd")
    sub = c.box(L, 86, 205, "subscription", "_on_cloud (raw=True)",
                ["PointCloud2 kept as CDR bytes", "QoS: the qos parameter"], NODE)
    queue = c.box(L + 245, 86, CW - 245, "queue", "_pending (deque)",
                  ["<= 2 scans (8 while tracking);", "full: the oldest is skipped"], NODE)
    c.arrow([(sub.right, sub.cy), (queue.x, queue.cy)], "bytes", at=(sub.right + 20, sub.cy - 6), ha="center")
    c.box(R, 86, 195, "service relocalize", "_on_relocalize",
          ["Localizer.request_global(),", "then waits for the next pose"], NODE)
    pubs = c.box(R + 215, 86, CW - 215, "publishers", "outputs.py, tf_output.py",
                 ["pose, verified_pose, hypotheses, /tf", "(map -> odom), map_cloud, /diagnostics"], NODE)
    worker = c.box(L, 178, CW, "worker thread 'localizer-worker' (prepare)", "_work, _handle",
                   ["deserialize, then Localizer.prepare_cloud(msg, index) (decode + prepare);",
                    "REJECTED, BUFFERING: counted (diagnostics.py); a Pending: to the denoiser thread"], NODE)
    den = c.box(R, 178, CW, "denoiser thread 'localizer-denoiser' (finish)", "_denoise_work, _finish",
                ["Localizer.finish(pending), then publish (messages.py);",
                 "pipelined: false: the worker runs finish itself"], NODE)
    c.arrow([(queue.cx, queue.bottom), (queue.cx, worker.y)], "raw bytes, arrival, index",
            at=(queue.cx + 8, queue.bottom + 16))
    c.arrow([(worker.right, worker.cy), (den.x, den.cy)], "Pending", at=(gx, worker.cy - 6), ha="center")
    c.text(gx, worker.cy + 14, "one slot", size=BODY, ha="center", italic=True)
    c.arrow([(pubs.cx, den.y), (pubs.cx, pubs.bottom)], "POSE Result", at=(pubs.cx + 8, den.y - 6))
    return worker, den


def _core(c: Canvas, L: float, R: float, CW: float, gx: float, worker: Box, den: Box, note: dict,
          head: dict) -> None:
    """The Localizer and its stages, in the column of the thread that runs them."""
    c.frame(15, 284, W - 30, 590, "core: bevdiffloc_core (no rclpy)", "#fbfbfb")
    loc = c.box(L, 312, R + CW - L, "the orchestrator", "bevdiffloc_core/localizer.py: Localizer",
                ["feed(frame) = finish(prepare(frame)). Holds a TupleStage, a PoseOutput and a MapStage "
                 "(None without a map); reaches the model and the map only through protocols.py."], CORE)
    for thread, label in ((worker, "prepare_cloud"), (den, "finish")):
        x = thread.right - 90
        c.arrow([(x, thread.bottom), (x, loc.y)], label, at=(x + 8, loc.y - 8))
    c.text(L, loc.bottom + 22, "prepare: check, code, cache (only it touches the buffer)", **head)
    c.text(R, loc.bottom + 22, "finish: place the scan (may run while prepare takes the next)", **head)

    y0 = loc.bottom + 36
    inp = c.box(L, y0, CW, "scan input", "bevdiffloc_core/scan_input.py: decode, check",
                ["decode(msg) -> bags.Frame; check(frame) -> Rejection | None",
                 "refused: REJECTED, its reason from result.py REASONS"], INPUT)
    code = c.box(L, inp.bottom + 42, CW, "the model: code_batch",
                 "protocols.PoseModel = estimator.py: Estimator",
                 ["BEV image: bev.py BEVConfig.image",
                  "encoder: model/network.py BEVDiffLoc (model/mfa.py, model/vit.py)",
                  "database query: database.py FeatureDatabase, query_turns exact turns"], MODEL)
    c.arrow([(L + 40, inp.bottom), (L + 40, code.y)], "Frame: points (N, 3) float32, stamp_ns, index")
    tup = c.box(L, code.bottom + 42, CW, "tuple stage", "bevdiffloc_core/tuples.py: TupleStage",
                ["TupleBuffer (by stamp or frame index) + rejected-scan bookkeeping",
                 "-> Selection; no full past tuple: BUFFERING (no_tuple_yet, tuple_frame_invalid)"], TUPLES)
    c.arrow([(L + 40, code.bottom), (L + 40, tup.y)],
            "FrameCode (estimates.py): feature, nearest entries' poses, sims, codes")
    c.text(L, tup.bottom + 22, "global mode with a map (tracking: false): prepare also runs estimate",
           **note)
    c.text(L, tup.bottom + 35, "and hypotheses, so the worker carries the model while finish registers.",
           **note)
    c.box(L, tup.bottom + 52, CW, "the interfaces", "bevdiffloc_core/protocols.py",
          ["PoseModel: code_batch, estimate, hypotheses, keep_neighbours, set_covariance, ...",
           "MapPolicy: wants_cloud, track, needs_model, decide, neighbours, reset, ...",
           "tests/fakes.py implements PoseModel for the Localizer's tests"], CORE)

    track = c.box(R, y0, CW, "the map stage: track", "protocols.MapPolicy = mapping/stage.py: MapStage",
                  ["Tracker.predict -> MapVerifier.track (fine stage, then a turn search);",
                   "the model runs without a verified track, when its check is due, on relocalize"],
                  MAP, dashed=True)
    est = c.box(R, track.bottom + 42, CW, "the model: estimate, hypotheses",
                "protocols.PoseModel = estimator.py: Estimator",
                ["estimate(tuples, model_pose): denoiser model/denoiser.py + DDIM",
                 "(model/diffusion.py) guided by the codes' entries; lookup; fused (default)",
                 "hypotheses(code): database entries over the 4 turns"], MODEL)
    c.arrow([(R + 40, track.bottom), (R + 40, est.y)], "tracked: Verdict (mapping/verifier.py) or None",
            dashed=True)
    dec = c.box(R, est.bottom + 42, CW, "the map stage: global step, decide",
                "mapping/stage.py: MapStage.decide",
                ["hypotheses_of, MapVerifier.global_step (mapping/verifier.py): MapMatcher",
                 "(mapping/matcher.py, small_gicp) on PointMap (mapping/pointmap.py)"], MAP, dashed=True)
    c.arrow([(R + 40, est.bottom), (R + 40, dec.y)],
            "PoseEstimate (estimates.py): x, y, yaw, covariance, ...")
    out = c.box(R, dec.bottom + 42, CW, "pose output", "bevdiffloc_core/pose_output.py: PoseOutput",
                ["sensor -> base frame (base_to_sensor); flags out_of_bounds, low_confidence;",
                 "covariance6: the ROS 6 x 6; not finite: REJECTED"], OUTPUT)
    c.arrow([(R + 40, dec.bottom), (R + 40, out.y)], "Decision: chosen Verdict or None, mode, hypotheses",
            dashed=True)
    c.text(R, out.bottom + 22, "without a map: finish = estimate -> PoseOutput.model", **note)

    # the hand-off between the columns, and the answer back to the denoiser thread
    c.arrow([(tup.right, tup.cy), (gx, tup.cy), (gx, track.cy), (track.x, track.cy)])
    c.text(gx - 8, (tup.cy + track.cy) / 2, "Pending (result.py): the tuple's FrameCodes, the cloud",
           size=BODY, italic=True, ha="center", va="center", rotation=90)
    rx = R + CW + 14
    c.arrow([(out.right, out.cy), (rx, out.cy), (rx, den.cy), (den.right, den.cy)])
    c.text(rx - 7, (out.cy + y0) / 2, "Result (result.py): POSE or REJECTED", size=BODY, italic=True,
           ha="center", va="center", rotation=90)


def _offline(c: Canvas, left: float, right: float) -> None:
    """The batch path: the same Localizer pieces, one chip each, coloured as their stage."""
    top = 888.0
    c.frame(15, top, W - 30, H - top - 10, "offline: bevdiffloc_core/batch.py, localize_frames: the same "
            "pieces, batched", "#fbfbfb")
    chips = [("check", "scan input", INPUT), ("encode_batch", "code_batch, many scans", MODEL),
             ("add", "tuple stage", TUPLES), ("estimates", "estimate, batch_size tuples", MODEL),
             ("complete", "map stage, pose output", OUTPUT)]
    gap = 34.0
    cw, cy = (right - left - 4 * gap) / 5, top + 30
    for k, (name, what, colour) in enumerate(chips):
        x = left + k * (cw + gap)
        c.chip(x, cy, cw, 38, name, what, colour)
        if k:
            c.arrow([(x - gap, cy + 19), (x, cy + 19)])
    c.text(left, cy + 58, "One Result per frame, in order, equal to [localizer.feed(f) for f in frames]; "
           "tracking against a map: one scan at a time, as the node.", size=BODY)
    c.text(left, cy + 72, "Used by cli/bag_to_poses.py (outputs.py, writers.py), cli/evaluate.py, "
           "bevdiffloc_ros/demo.py and bench/bench_batch.py; tools/map_eval.py calls feed scan by scan.",
           size=BODY)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.draw_architecture",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT,
                        help="file to write: .svg (default docs/scan_path.svg), or .png for a preview")
    args = parser.parse_args(argv)
    with matplotlib.rc_context():
        matplotlib.rcdefaults()  # the built-in style, whatever a matplotlibrc or an earlier caller set
        matplotlib.rcParams.update(RC)
        fig = draw()
        args.out.parent.mkdir(parents=True, exist_ok=True)
        kind = args.out.suffix.lstrip(".").lower() or "svg"
        fig.savefig(args.out, format=kind, metadata=METADATA if kind == "svg" else None)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

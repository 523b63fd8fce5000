"""The resumable step loop both staged stages run (encoder and denoiser).

Per step: the learning rate of the warm-up + cosine schedule (``config.lr_factor``), the stage's own
loss (``step_fn``), backward, gradient-norm clip, optimiser step, one CSV row. Every
``checkpoint_every`` steps and at the end, the modules, the optimiser and the step are written to the
state file (a temporary file renamed over it, so a stop never leaves a truncated state); a later
run with the same settings resumes from it. A stage draws each step's data from (seed, step), so a
resumed run continues exactly.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from ..progress import progress as progress_bar
from .config import lr_factor

__all__ = ["StepLoop", "run_steps"]


@dataclass
class StepLoop:
    """What a stage trains and where it keeps its state.

    modules: the state file's entries (name -> module; a name missing from an older state file is
    left as initialised when ``partial`` holds it). config: the stage's settings as a dict, stored
    with the state; ``same_config(saved)`` says whether a saved state may be resumed. columns: the
    names of the extra values ``step_fn`` logs, in CSV order (after step, lr, loss).
    """

    name: str
    state_path: Path
    log_path: Path
    modules: dict[str, nn.Module]
    params: list
    optimizer: torch.optim.Optimizer
    config: dict
    steps: int
    lr: float
    warmup_steps: int
    grad_clip: float
    checkpoint_every: int
    columns: tuple[str, ...] = ()
    same_config: Callable[[dict], bool] | None = None
    partial: frozenset[str] = field(default_factory=frozenset)

    def resume(self, log=print) -> int:
        """Load the state file when present -> the step to continue from (0 without one)."""
        if not self.state_path.is_file():
            return 0
        st = torch.load(self.state_path, map_location="cpu", weights_only=True)
        saved = st.get("config") or {}
        same = self.same_config(saved) if self.same_config else saved == self.config
        if not same:
            raise ValueError(f"{self.state_path} was written by another {self.name} config; delete it or "
                             f"restore that config")
        for key, module in self.modules.items():
            if key in st:
                module.load_state_dict(st[key], strict=key not in self.partial)
            elif key not in self.partial:
                raise ValueError(f"{self.state_path} holds no '{key}' state; delete it to start afresh")
        self.optimizer.load_state_dict(st["optimizer"])
        start = int(st["step"])
        log(f"{self.name}: resumed at step {start} of {self.steps}")
        return start

    def save(self, step: int) -> None:
        tmp = self.state_path.with_suffix(".tmp")
        state = {"config": self.config, "step": step, "optimizer": self.optimizer.state_dict()}
        state.update({k: m.state_dict() for k, m in self.modules.items()})
        torch.save(state, tmp)
        tmp.replace(self.state_path)


def run_steps(loop: StepLoop, step_fn: Callable[[int], tuple[torch.Tensor, dict]], *,
              start: int | None = None, progress: bool = True, log=print) -> int:
    """Run ``loop`` from its saved step (or ``start``) to ``loop.steps``; ``step_fn(step) -> (loss,
    extra values by column name)`` computes one step's loss. Returns the steps run."""
    loop.state_path.parent.mkdir(parents=True, exist_ok=True)
    first = loop.resume(log) if start is None else int(start)
    if first >= loop.steps:
        return 0
    if first == 0:
        loop.log_path.write_text(",".join(("step", "lr", "loss", *loop.columns, "wall_s")) + "\n")
    bar = progress_bar(range(first, loop.steps), desc=loop.name, unit="step", disable=not progress,
                       initial=first, total=loop.steps)
    t0 = time.perf_counter()
    for step in bar:
        for g in loop.optimizer.param_groups:
            g["lr"] = loop.lr * lr_factor(step, loop.warmup_steps, loop.steps)
        loss, extra = step_fn(step)
        loop.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(loop.params, loop.grad_clip)
        loop.optimizer.step()
        bar.set_postfix(loss=f"{loss.item():.3f}")
        values = [f"{extra[c]:.4f}" for c in loop.columns]
        with open(loop.log_path, "a") as fh:
            lr = loop.optimizer.param_groups[0]["lr"]
            fh.write(",".join((str(step + 1), f"{lr:.3e}", f"{loss.item():.4f}", *values,
                               f"{time.perf_counter() - t0:.1f}")) + "\n")
        if (step + 1) % loop.checkpoint_every == 0 or step + 1 == loop.steps:
            loop.save(step + 1)
    return loop.steps - first

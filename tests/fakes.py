"""A test double of ``protocols.PoseModel``: subclasses say how a cloud becomes a feature
(:meth:`FakeModel.features`) and how a batch of tuples becomes poses (:meth:`FakeModel.poses`)."""

from __future__ import annotations

import torch

from bevdiffloc_core.estimator import FrameCode


class FakeModel:
    """The whole PoseModel interface with a model's plain answers: no database, no bounds unless
    ``map_info`` has them, every covariance model recorded in ``covariance_model``."""

    tuple_size = 3
    map_info: dict = {}
    has_database = False
    name = "a test model"
    covariance_model: tuple = ()

    def features(self, clouds) -> torch.Tensor:
        """Clouds [(N_i, 3)] -> features (B, D)."""
        raise NotImplementedError

    def poses(self, features: torch.Tensor, num_samples: int, steps: int, seed) -> list:
        """Features (B, T, D) -> one PoseEstimate per tuple."""
        raise NotImplementedError

    def code_batch(self, points_list) -> list[FrameCode]:
        return [FrameCode(f) for f in self.features(points_list)]

    def estimate(self, tuples, num_samples, steps, seed=None, model_pose="fused") -> list:
        if model_pose == "lookup":
            raise ValueError("a test model has no feature database")
        feats = torch.stack([torch.stack([c.feature for c in t]) for t in tuples])
        return self.poses(feats, num_samples, steps, seed)

    def hypotheses(self, code, points, k, turn_k):
        return None

    def headed_hypotheses(self, points, degrees, k):
        return None

    def keep_neighbours(self, k: int) -> None:
        pass

    def set_covariance(self, *values) -> None:
        self.covariance_model = values

    def in_bounds(self, x: float, y: float) -> bool:
        b = self.map_info.get("bounds")
        return not b or bool(b[0] <= x <= b[2] and b[1] <= y <= b[3])

    def encode_batch_hint(self) -> int:
        return 16

    def share(self) -> None:
        pass

"""Settings of the render-and-compare search (:class:`PoseConfig`).

Each field carries its help text (and, for the fields the command line sets, its option
name and range) in its metadata (:func:`nemopose.settings.setting`), so that ``nemopose
evaluate``, ``infer`` and ``visualize`` generate their pose options from the fields with
the generator every settings class uses (:func:`nemopose.settings.click_options`), and the
two cannot drift apart.

This module is light (no torch import) so that ``nemopose --help`` stays fast.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from ..settings import setting

if TYPE_CHECKING:
    import torch

__all__ = ["PoseConfig", "SolverInputError", "INIT_SAMPLES", "BACKENDS"]

#: The initial-grid sizes there are (the keys of :data:`nemopose.pose.grid.INIT_GRIDS`).
INIT_SAMPLES = (1, 6, 12, 36, 72, 144)
#: The objective's backends (:data:`nemopose.pose.objective.OBJECTIVE_BACKENDS`).
BACKENDS = ("auto", "numba", "torch")


class SolverInputError(ValueError):
    """Inputs of the pose solver have the wrong shape or meaning."""


@dataclass(frozen=True)
class PoseConfig:
    """Settings of the render-and-compare search (defaults: the published ones).

    Each field is declared once (:func:`nemopose.settings.setting`): its help and, for the
    fields the command line sets, its option name and range, from which ``evaluate``,
    ``infer`` and ``visualize`` generate their pose options (``cli._pose_options``)."""

    init_samples: int = setting(
        144,
        "Initial poses scored before refining the best (12 azimuths x 4 elevations x 3 thetas = 144).",
        choices=INIT_SAMPLES,
    )
    steps: int = setting(300, "Adam steps of the refinement (0: return the best initial pose).", at_least=0)
    lr: float = setting(0.05, "Adam learning rate at the start (x0.2 every 100 steps).", above=0)
    betas: tuple[float, float] = setting((0.4, 0.6), "Adam betas.", cli=False)
    eps: float = setting(1e-8, "Adam epsilon.", cli=False)
    lr_decay: float = setting(
        0.2, "The learning rate is multiplied by this every ``lr_decay_every`` steps (compounding).", cli=False
    )
    lr_decay_every: int = setting(100, "Steps between learning-rate decays.", cli=False)
    clutter: bool = setting(
        True, "Use the clutter model (--no-clutter: the paper's 'w/o outlier' ablation, loss 1 - mean s_obj)."
    )
    clutter_centers: int = setting(
        1,
        "Clutter vectors (1: the normalised mean of the clutter bank; more: k-means centres, best per pixel).",
        at_least=1,
    )
    translation: bool = setting(
        False, "Also optimise a 2D shift of the object centre (for objects not centred in the crop)."
    )
    distance: float | None = setting(
        None, "Start distance at focal 1; None: the category's (``grid.CLASS_DISTANCES``).", cli=False
    )
    batch_size: int = setting(
        32,
        "Pose hypotheses (image x subtype) optimised together; memory about 4 B x vertices x feature cells each.",
        flag="solver_batch",
        at_least=1,
    )
    backend: str = setting(
        "auto",
        "Objective kernel: numba (CPU), torch (any device), auto (numba on CPU, torch on CUDA).",
        choices=BACKENDS,
    )
    znear: float = setting(
        1e-3, "Faces with a corner closer than this (feature-pixel depth units = CAD units) are culled.", cli=False
    )

    def __post_init__(self):
        if self.init_samples not in INIT_SAMPLES:
            raise SolverInputError(f"init_samples must be one of {sorted(INIT_SAMPLES)}; got {self.init_samples}")
        if self.steps < 0 or self.lr_decay_every < 1 or self.batch_size < 1:
            raise SolverInputError("steps must be >= 0, lr_decay_every and batch_size >= 1")
        if not (
            0 < self.lr < math.inf
            and 0 <= self.betas[0] < 1
            and 0 <= self.betas[1] < 1
            and 0 < self.lr_decay < math.inf
        ):
            raise SolverInputError(
                f"bad Adam settings lr={self.lr}, betas={self.betas}, lr_decay={self.lr_decay} (lr: --lr)"
            )
        if self.distance is not None and not 0 < self.distance < math.inf:
            raise SolverInputError(f"distance must be positive; got {self.distance}")
        if self.backend not in BACKENDS:
            raise SolverInputError(f"backend must be one of {BACKENDS}; got {self.backend!r}")
        centers = self.clutter_centers
        if isinstance(centers, bool) or not isinstance(centers, int) or centers < 1:
            raise SolverInputError(f"clutter_centers must be a whole number >= 1; got {self.clutter_centers!r}")

    def lr_at(self, step: torch.Tensor) -> torch.Tensor:
        """Learning rate at (E,) step indices: ``lr * lr_decay ** (step // lr_decay_every)``."""
        import torch  # here, not above: the module stays light for the command line's --help

        return self.lr * self.lr_decay ** torch.div(step, self.lr_decay_every, rounding_mode="floor").to(torch.float64)

"""Learning-rate schedules as pure functions of the optimiser step.

The learning rate of step ``s`` (0-based: the ``s``-th optimiser step of the run, in
epoch ``s // steps_per_epoch``) is computed from the base rate every step instead of
being multiplied in place, so it cannot drift, never fails to compound, and a resumed
run gets exactly the rate it would have had:

* ``constant``: ``lr``;
* ``step``: ``lr * gamma ** k`` with ``k`` the number of milestones ``<= epoch``
  (milestones ``(100, 200)``, gamma 0.2: ``lr`` for epochs 0-99, ``0.2 lr`` for 100-199,
  ``0.04 lr`` from 200 on);
* ``cosine``: ``lr_min + (lr - lr_min) (1 + cos(pi s / total_steps)) / 2``, from ``lr``
  at step 0 down to (almost) ``lr_min`` at the last step.
"""

from __future__ import annotations

import bisect
import math

__all__ = ["learning_rate"]


def learning_rate(config, step: int, steps_per_epoch: int, total_steps: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based).

    Args:
        config: a :class:`~nemopose.engine.config.TrainConfig` (``lr``, ``lr_schedule``,
            ``lr_milestones``, ``lr_gamma``, ``lr_min``).
        step: 0-based optimiser step.
        steps_per_epoch: optimiser steps in one epoch (>= 1).
        total_steps: steps of the whole run (>= 1; used by ``cosine``).
    """
    if step < 0 or steps_per_epoch < 1 or total_steps < 1:
        raise ValueError(
            f"invalid schedule position: step={step}, steps_per_epoch={steps_per_epoch}, total_steps={total_steps}"
        )
    base = float(config.lr)
    if config.lr_schedule == "constant":
        return base
    if config.lr_schedule == "step":
        epoch = step // steps_per_epoch
        passed = bisect.bisect_right(list(config.lr_milestones), epoch)
        return base * float(config.lr_gamma) ** passed
    if config.lr_schedule == "cosine":
        t = min(step, total_steps) / total_steps
        return float(config.lr_min) + (base - float(config.lr_min)) * 0.5 * (1.0 + math.cos(math.pi * t))
    raise ValueError(f"unknown lr_schedule {config.lr_schedule!r}")

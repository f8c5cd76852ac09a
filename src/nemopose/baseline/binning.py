"""Angle bins of the pose-as-classification baselines, and decoding bins back to angles.

Each of the three angles is classified into equal-width bins (cross-entropy per angle).
The defaults are 15-degree bins for all three (``PoseBins.default()``):

=============  ==========  ======================================================
angle          bins        bin ``k``
=============  ==========  ======================================================
azimuth        24, circle  centred on ``k * 15 deg``: covers ``[k 15 - 7.5, k 15 + 7.5)``
                           degrees (bin 0 is ``[352.5, 360) u [0, 7.5)``, the frontal view)
elevation      12, line    ``[-90 + 15 k, -90 + 15 (k + 1))`` degrees, centre
                           ``-82.5 + 15 k``; values outside ``[-90, 90]`` go to the end bins
theta          24, circle  centred on ``k * 15 deg`` like the azimuth (bin 0 is the
                           upright image, bin 12 the upside-down one at +-180 deg)
=============  ==========  ======================================================

Circular bins are centred on multiples of the bin width, so the views an annotator or
a canonical setup most often produces (azimuth 0 / 90 / 180 / 270, theta 0) are bin
centres, and a bin never straddles a wrap-around that a linear index would break.

Decoding (:meth:`AngleBins.decode`):

* ``refine='none'``: the centre of the arg-max bin;
* ``refine='soft'``: a soft-argmax in the arg-max bin's neighbourhood: with ``p`` the
  softmax over all bins, ``k`` the arg-max and ``N = {k-1, k, k+1}`` (wrapping on the
  circle; on the elevation line a missing neighbour is left out),
  ``angle = centre(k) + width * sum_{j in N} p_j (j - k) / sum_{j in N} p_j``, i.e. the
  probability-weighted mean of the neighbouring centres measured from ``centre(k)``
  (unwrapped, so it is safe across 0 / 2 pi). Because ``p_k`` is the largest of the
  three, the offset is at most half a bin: the refined angle stays inside the
  predicted bin.

Decoded angles follow :mod:`nemopose.geometry`: radians, azimuth in ``[0, 2 pi)``,
elevation in ``[-pi/2, pi/2]``, theta in ``(-pi, pi]``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Literal

import torch

from ..geometry.rotations import WRAPS, wrap_angle

__all__ = ["AngleBins", "PoseBins", "REFINE_MODES", "wrap_angle"]

TWO_PI = 2.0 * math.pi
#: ``decode`` modes: the bin centre, or the soft-argmax within the bin's neighbourhood.
REFINE_MODES = ("none", "soft")


@dataclass(frozen=True)
class AngleBins:
    """``count`` equal bins of one angle, on the circle or on an interval.

    Args:
        count: number of bins (classes), >= 1.
        circular: True: bins tile the circle, width ``2 pi / count``, bin ``k`` centred on
            ``k * width`` and covering ``[centre - width/2, centre + width/2)``;
            False: bins tile ``[low, high]``, bin ``k`` covers
            ``[low + k width, low + (k+1) width)`` (the last one includes ``high``).
        low, high: the interval of linear bins (radians); unused on the circle.
        wrap: range of decoded circular angles, ``'0,2pi'`` or ``'-pi,pi'``.
    """

    count: int
    circular: bool
    low: float = 0.0
    high: float = TWO_PI
    wrap: Literal["0,2pi", "-pi,pi"] = "0,2pi"

    def __post_init__(self):
        if isinstance(self.count, bool) or not isinstance(self.count, int) or self.count < 1:
            raise ValueError(f"bin count must be a positive integer; got {self.count!r}")
        if self.wrap not in WRAPS:
            raise ValueError(f"wrap must be one of {WRAPS}; got {self.wrap!r}")
        if not self.circular and not (math.isfinite(self.low) and math.isfinite(self.high) and self.high > self.low):
            raise ValueError(f"linear bins need finite low < high; got [{self.low}, {self.high}]")

    @property
    def width(self) -> float:
        """Bin width in radians."""
        return TWO_PI / self.count if self.circular else (self.high - self.low) / self.count

    def centres(self, dtype=torch.float64, device=None) -> torch.Tensor:
        """(count,) bin centres, radians, in the decoded range."""
        k = torch.arange(self.count, dtype=dtype, device=device)
        if self.circular:
            return wrap_angle(k * self.width, self.wrap)
        return self.low + (k + 0.5) * self.width

    def index(self, angle) -> torch.Tensor:
        """(...) int64 bin of each angle (radians, any range on the circle; clamped to the
        end bins on the line)."""
        angle = torch.as_tensor(angle, dtype=torch.float64)
        if not torch.isfinite(angle).all():
            raise ValueError("angles to bin must be finite")
        if self.circular:
            shifted = wrap_angle(angle + 0.5 * self.width, "0,2pi")
            return torch.floor(shifted / self.width).long().clamp_(0, self.count - 1)
        return torch.floor((angle - self.low) / self.width).long().clamp_(0, self.count - 1)

    def centre(self, index: torch.Tensor) -> torch.Tensor:
        """(...) float64 centres of bins ``index`` (int64)."""
        index = torch.as_tensor(index)
        if ((index < 0) | (index >= self.count)).any():
            raise ValueError(f"bin index out of range [0, {self.count})")
        return self.centres(device=index.device)[index]

    def decode(self, logits: torch.Tensor, refine: str = "none") -> torch.Tensor:
        """Angles (N,) float64 from class scores (N, count) (see the module docstring)."""
        if logits.dim() != 2 or logits.shape[1] != self.count:
            raise ValueError(f"expected logits of shape (N, {self.count}); got {tuple(logits.shape)}")
        if refine not in REFINE_MODES:
            raise ValueError(f"refine must be one of {REFINE_MODES}; got {refine!r}")
        logits = logits.detach().to(torch.float64)
        k = logits.argmax(dim=1)  # (N,)
        centre = self.centre(k)
        if refine == "none" or (self.circular and self.count < 3) or self.count == 1:
            return centre  # with < 3 bins on the circle the neighbours are ambiguous
        probs = torch.softmax(logits, dim=1)
        steps = torch.tensor([-1, 0, 1], device=logits.device)
        neighbours = k[:, None] + steps  # (N, 3)
        if self.circular:
            valid = torch.ones_like(neighbours, dtype=torch.bool)
            neighbours = torch.remainder(neighbours, self.count)
        else:
            valid = (neighbours >= 0) & (neighbours < self.count)
            neighbours = neighbours.clamp(0, self.count - 1)
        weights = torch.gather(probs, 1, neighbours) * valid  # (N, 3)
        offset = self.width * (weights * steps.to(weights)).sum(1) / weights.sum(1)
        angle = centre + offset
        return wrap_angle(angle, self.wrap) if self.circular else angle

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, obj, where: str = "<bins>") -> "AngleBins":
        if not isinstance(obj, dict) or set(obj) != {"count", "circular", "low", "high", "wrap"}:
            raise ValueError(f"{where}: expected an object with count, circular, low, high, wrap; got {obj!r}")
        try:
            return cls(**obj)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{where}: {err}") from None


@dataclass(frozen=True)
class PoseBins:
    """The bins of the three angles (see the module docstring)."""

    azimuth: AngleBins
    elevation: AngleBins
    theta: AngleBins

    NAMES = ("azimuth", "elevation", "theta")

    @classmethod
    def default(cls, azimuth: int = 24, elevation: int = 12, theta: int = 24) -> "PoseBins":
        """Circular azimuth bins (``[0, 2 pi)``), elevation bins over ``[-pi/2, pi/2]``,
        circular theta bins (``(-pi, pi]``); 24 / 12 / 24 gives 15 degrees each."""
        return cls(
            azimuth=AngleBins(azimuth, circular=True, wrap="0,2pi"),
            elevation=AngleBins(elevation, circular=False, low=-math.pi / 2, high=math.pi / 2),
            theta=AngleBins(theta, circular=True, wrap="-pi,pi"),
        )

    @property
    def counts(self) -> tuple[int, int, int]:
        return (self.azimuth.count, self.elevation.count, self.theta.count)

    def items(self):
        return [(name, getattr(self, name)) for name in self.NAMES]

    def labels(self, azimuth, elevation, theta) -> torch.Tensor:
        """(N, 3) int64 bin indices of ``(azimuth, elevation, theta)`` (N,) radians."""
        return torch.stack(
            [self.azimuth.index(azimuth), self.elevation.index(elevation), self.theta.index(theta)], dim=-1
        )

    def decode(self, logits: dict, refine: str = "none") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(azimuth, elevation, theta)`` (N,) float64 radians from
        ``{'azimuth': (N, n_a), 'elevation': (N, n_e), 'theta': (N, n_t)}`` scores."""
        return tuple(bins.decode(logits[name], refine) for name, bins in self.items())

    def to_json(self) -> dict:
        return {name: bins.to_json() for name, bins in self.items()}

    @classmethod
    def from_json(cls, obj, where: str = "<bins>") -> "PoseBins":
        if not isinstance(obj, dict) or set(obj) != set(cls.NAMES):
            raise ValueError(f"{where}: expected an object with keys {list(cls.NAMES)}; got {obj!r}")
        return cls(**{name: AngleBins.from_json(obj[name], f"{where}.{name}") for name in cls.NAMES})

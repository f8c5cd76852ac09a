"""Neural mesh feature banks: one feature vector per mesh vertex plus a clutter bank.

A NeMo model of a category holds, for each mesh subtype ``s`` (one for SingleCuboid, one
per CAD subtype for MultiCuboid), a bank ``theta_s`` of ``V_s`` unit feature vectors, one
per mesh vertex, and one clutter bank shared by all subtypes: ``num_clutter`` unit
background features kept as a FIFO ring (5 * 512 = 2560 in the paper's setup).

Both are trained without gradients (see :mod:`nemopose.model.loss`), after each
optimiser step:

* vertex rows ``theta <- normalize(m theta + (1 - m) mean(f))`` with momentum
  ``m = 0.9`` and ``f`` the backbone features sampled at the vertex in the batch's images
  of that subtype (:meth:`NeuralMeshModel.update_vertices`);
* clutter rows are overwritten, oldest first, with the batch's background features
  (:meth:`NeuralMeshModel.update_clutter`).

Without contrastive training (``nemopose train --objective accumulate``) the vertex rows
are instead the normalised means of the summed features (:meth:`NeuralMeshModel.vertex_sums`,
:meth:`~NeuralMeshModel.set_vertex_means`); the clutter ring is filled as above.

Everything is stored in registered buffers, so it is saved in ``state_dict`` and moved by
``.to()``.
"""

from __future__ import annotations

from typing import Literal, Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["NeuralMeshModel", "BankInputError", "clutter_centers"]


class BankInputError(ValueError):
    """Inputs to the feature banks (or the loss) have the wrong shape or meaning."""


def _random_unit(shape: tuple[int, ...], generator: torch.Generator | None) -> torch.Tensor:
    # Normalised Gaussian samples are uniform on the unit sphere.
    return F.normalize(torch.randn(shape, generator=generator), dim=-1)


class NeuralMeshModel(nn.Module):
    """Per-subtype vertex feature banks and one shared clutter bank.

    Args:
        num_vertices: ``V_s`` for each subtype ``s = 0 .. S - 1`` (the meshes' vertex counts).
        feature_dim: ``D``, the feature length (128 in the paper).
        num_clutter: ``K``, rows of the clutter bank (``num_noise * max_group``, 5 * 512).
        momentum: ``m`` in ``theta <- normalize(m theta + (1 - m) mean f)``.
        vertex_mean: how ``mean f`` is taken over the batch's images of one subtype.
            ``'visible'`` (default): the mean over the images where the vertex is visible,
            so a vertex seen once moves as far as one seen in every image.
            ``'batch'``: the published release's rule, ``mean_batch(visible * f)``, the
            mean over all the subtype's images with zeros where the vertex is hidden, so
            rarely-seen vertices move less. In both modes a vertex hidden in every image
            of its subtype keeps its row exactly.
        generator: random generator for the initial rows (uniform on the unit sphere).

    Buffers:
        vertex_features: (S, Vmax, D); row ``[s, v]`` is the feature of vertex ``v`` of
            subtype ``s`` for ``v < V_s``; rows ``v >= V_s`` are zero padding.
        num_vertices: (S,) int64, ``V_s``.
        clutter_features: (K, D) unit rows.
        clutter_pointer: () int64, the clutter row the next background feature replaces.
    """

    def __init__(
        self,
        num_vertices: Sequence[int],
        feature_dim: int = 128,
        num_clutter: int = 2560,
        momentum: float = 0.9,
        vertex_mean: Literal["visible", "batch"] = "visible",
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        counts = [int(v) for v in num_vertices]
        if not counts or min(counts) < 1:
            raise BankInputError(f"num_vertices must list at least one positive count; got {list(num_vertices)}")
        if feature_dim < 1 or num_clutter < 1:
            raise BankInputError(f"feature_dim and num_clutter must be positive; got {feature_dim}, {num_clutter}")
        if not 0.0 <= momentum <= 1.0:
            raise BankInputError(f"momentum must lie in [0, 1]; got {momentum}")
        if vertex_mean not in ("visible", "batch"):
            raise BankInputError(f"vertex_mean must be 'visible' or 'batch'; got {vertex_mean!r}")
        self.momentum = float(momentum)
        self.vertex_mean = vertex_mean

        n = torch.tensor(counts, dtype=torch.int64)
        vmax = max(counts)
        valid = torch.arange(vmax)[None, :] < n[:, None]
        theta = _random_unit((len(counts), vmax, feature_dim), generator) * valid[..., None]
        self.register_buffer("vertex_features", theta)
        self.register_buffer("num_vertices", n)
        self.register_buffer("clutter_features", _random_unit((num_clutter, feature_dim), generator))
        self.register_buffer("clutter_pointer", torch.zeros((), dtype=torch.int64))

    @classmethod
    def from_meshes(cls, meshes, **kwargs) -> "NeuralMeshModel":
        """Banks for a list of :class:`nemopose.mesh.Mesh`, one subtype per mesh."""
        return cls([m.num_vertices for m in meshes], **kwargs)

    # ------------------------------------------------------------------ sizes
    @property
    def num_subtypes(self) -> int:
        return self.vertex_features.shape[0]

    @property
    def max_vertices(self) -> int:
        return self.vertex_features.shape[1]

    @property
    def feature_dim(self) -> int:
        return self.vertex_features.shape[2]

    @property
    def num_clutter(self) -> int:
        return self.clutter_features.shape[0]

    def extra_repr(self) -> str:
        return (
            f"num_vertices={self.num_vertices.tolist()}, feature_dim={self.feature_dim}, "
            f"num_clutter={self.num_clutter}, momentum={self.momentum}, vertex_mean={self.vertex_mean!r}"
        )

    # ------------------------------------------------------------------ access
    def vertex_bank(self, subtype: int) -> torch.Tensor:
        """(V_s, D): the vertex features of one subtype (a view of the buffer)."""
        if not 0 <= subtype < self.num_subtypes:
            raise BankInputError(f"subtype must lie in [0, {self.num_subtypes}); got {subtype}")
        return self.vertex_features[subtype, : int(self.num_vertices[subtype])]

    def vertex_valid(self, num_rows: int | None = None) -> torch.Tensor:
        """(S, num_rows) bool: ``[s, v]`` is True where ``v < V_s`` (a real vertex row)."""
        num_rows = self.max_vertices if num_rows is None else num_rows
        return torch.arange(num_rows, device=self.num_vertices.device)[None, :] < self.num_vertices[:, None]

    def batch_banks(self, subtype: torch.Tensor, num_rows: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The vertex bank of each image's subtype, padded to ``num_rows`` rows.

        Args:
            subtype: (B,) int64 subtype index per image.
            num_rows: rows to return (default ``max_vertices``); extra rows are zero.
        Returns:
            theta (B, num_rows, D) and valid (B, num_rows) bool (``v < V_{subtype[b]}``).
        """
        subtype = self.check_subtype(subtype)
        num_rows = self.max_vertices if num_rows is None else num_rows
        theta = self.vertex_features[subtype]
        if num_rows <= self.max_vertices:
            theta = theta[:, :num_rows]
        else:
            theta = F.pad(theta, (0, 0, 0, num_rows - self.max_vertices))
        return theta, self.vertex_valid(num_rows)[subtype]

    def check_subtype(self, subtype: torch.Tensor) -> torch.Tensor:
        """Validate a (B,) subtype index tensor; returns it as int64 on the banks' device."""
        subtype = torch.as_tensor(subtype, device=self.vertex_features.device)
        if subtype.dim() != 1 or subtype.dtype.is_floating_point or subtype.dtype == torch.bool:
            raise BankInputError(
                f"expected subtype of shape (B,) and an integer dtype; got {tuple(subtype.shape)} {subtype.dtype}"
            )
        subtype = subtype.long()
        if subtype.numel() and (int(subtype.min()) < 0 or int(subtype.max()) >= self.num_subtypes):
            raise BankInputError(
                f"subtype indices must lie in [0, {self.num_subtypes}); got [{int(subtype.min())}, "
                f"{int(subtype.max())}]"
            )
        return subtype

    def check_visible(self, subtype: torch.Tensor, visible: torch.Tensor) -> None:
        """Raise unless ``visible`` (B, Vin) bool marks only real rows of each image's subtype."""
        if visible.dtype != torch.bool or visible.dim() != 2 or visible.shape[0] != subtype.shape[0]:
            raise BankInputError(
                f"expected visible of shape (B={subtype.shape[0]}, Vmax) and dtype bool; "
                f"got {tuple(visible.shape)} {visible.dtype}"
            )
        bad = visible & ~self.batch_banks(subtype, visible.shape[1])[1]
        if bad.any():
            b, v = (int(i) for i in bad.nonzero()[0])
            raise BankInputError(
                f"visible[{b}, {v}] is True but subtype {int(subtype[b])} has only "
                f"{int(self.num_vertices[subtype[b]])} vertices"
            )

    # ------------------------------------------------------------------ updates
    @torch.no_grad()
    def update_vertices(self, subtype: torch.Tensor, features: torch.Tensor, visible: torch.Tensor) -> None:
        """Momentum update of the vertex rows from one batch (no gradient).

        Args:
            subtype: (B,) int64, the subtype of each image.
            features: (B, Vin, D), ``features[b, v]`` the backbone feature sampled at
                vertex ``v`` in image ``b`` (anything where not visible).
            visible: (B, Vin) bool, True where vertex ``v`` is visible in image ``b``;
                must be False for ``v >= V_{subtype[b]}``.

        For every subtype ``s`` and vertex ``v`` visible in at least one of the batch's
        images of subtype ``s``: ``theta[s, v] <- normalize(m theta[s, v] + (1 - m) mu)``
        with ``mu`` as set by ``vertex_mean``; all other rows stay exactly as they were.
        """
        sums, seen = self.vertex_sums(subtype, features, visible)
        vin = sums.shape[1]
        if self.vertex_mean == "visible":
            mean = sums / seen.clamp(min=1)[..., None]
        else:
            images = F.one_hot(self.check_subtype(subtype), self.num_subtypes).sum(0)  # (S,) images per subtype
            mean = sums / images.clamp(min=1).to(sums.dtype)[:, None, None]
        old = self.vertex_features[:, :vin]
        new = F.normalize(self.momentum * old + (1.0 - self.momentum) * mean, dim=-1)
        self.vertex_features[:, :vin] = torch.where((seen > 0)[..., None], new, old)

    @torch.no_grad()
    def vertex_sums(
        self, subtype: torch.Tensor, features: torch.Tensor, visible: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per subtype and vertex, the sum of a batch's features where the vertex is visible.

        Args:
            subtype, features, visible: as :meth:`update_vertices` takes them: (B,) int64,
                (B, Vin, D) and (B, Vin) bool (False for ``v >= V_{subtype[b]}``).
        Returns:
            sums (S, V, D) in the banks' dtype, ``sums[s, v] = sum_b [subtype[b] = s]
            visible[b, v] features[b, v]``, and counts (S, V), the images summed (the
            number where the vertex is visible); ``V = min(Vin, max_vertices)``.
        """
        subtype = self.check_subtype(subtype)
        self.check_visible(subtype, visible)
        if features.dim() != 3 or features.shape[:2] != visible.shape or features.shape[2] != self.feature_dim:
            raise BankInputError(
                f"expected features of shape {tuple(visible.shape) + (self.feature_dim,)}; got {tuple(features.shape)}"
            )
        vin = min(visible.shape[1], self.max_vertices)  # rows beyond are never visible (checked)
        vis = visible[:, :vin].to(self.vertex_features.dtype)
        f = features[:, :vin].detach().to(self.vertex_features.dtype)
        onehot = F.one_hot(subtype, self.num_subtypes).to(vis.dtype)  # (B, S)
        sums = torch.einsum("bs,bv,bvd->svd", onehot, vis, f)  # (S, vin, D)
        return sums, torch.einsum("bs,bv->sv", onehot, vis)  # (S, vin): images where visible

    @torch.no_grad()
    def set_vertex_means(self, sums: torch.Tensor, counts: torch.Tensor) -> None:
        """Set the vertex rows to the normalised means of summed features (no momentum): the
        maximum-likelihood rows of the ablation "w/o contrastive" (unit rows, so the mean's
        direction is all that is kept).

        Args:
            sums: (S, V, D), any float dtype, per subtype and vertex the sum of its features
                over the images where it is visible (e.g. :meth:`vertex_sums` over a split).
            counts: (S, V), the number of those images; ``V <= max_vertices``.
        Row ``[s, v]`` becomes ``normalize(sums[s, v])`` where ``counts[s, v] > 0``; every
        other row keeps its value exactly.
        """
        S, vin = self.num_subtypes, sums.shape[1] if sums.dim() == 3 else -1
        if sums.shape != (S, vin, self.feature_dim) or counts.shape != (S, vin) or vin > self.max_vertices:
            raise BankInputError(
                f"expected sums of shape ({S}, V <= {self.max_vertices}, {self.feature_dim}) and counts ({S}, V); "
                f"got {tuple(sums.shape)} and {tuple(counts.shape)}"
            )
        old = self.vertex_features[:, :vin]
        new = F.normalize(sums.to(self.vertex_features.device, torch.float64), dim=-1).to(old.dtype)
        seen = (counts > 0).to(old.device)[..., None]
        self.vertex_features[:, :vin] = torch.where(seen & self.vertex_valid(vin)[..., None], new, old)

    @torch.no_grad()
    def update_clutter(self, features: torch.Tensor) -> None:
        """Write background features into the clutter ring, oldest rows first.

        Args:
            features: (N, D) background features; each is L2-normalised before storing.
                Feature ``i`` goes to row ``(pointer + i) % K``; when ``N > K`` only the
                last ``K`` survive, as if written one by one. The pointer advances by ``N``.
        """
        if features.dim() != 2 or features.shape[1] != self.feature_dim:
            raise BankInputError(
                f"expected clutter features of shape (N, {self.feature_dim}); got {tuple(features.shape)}"
            )
        n, k = features.shape[0], self.num_clutter
        if n == 0:
            return
        idx = torch.arange(max(0, n - k), n, device=self.clutter_features.device)
        rows = (self.clutter_pointer + idx) % k
        f = F.normalize(features.detach().to(self.clutter_features), dim=-1)
        self.clutter_features[rows] = f[idx]
        self.clutter_pointer.copy_((self.clutter_pointer + n) % k)

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def clutter_centers(self, k: int = 1, iterations: int = 20) -> torch.Tensor:
        """(k, D) unit clutter model vectors for render-and-compare, of this model's clutter
        bank (:func:`clutter_centers`)."""
        return clutter_centers(self.clutter_features, k, iterations)


@torch.no_grad()
def clutter_centers(bank: torch.Tensor, k: int = 1, iterations: int = 20) -> torch.Tensor:
    """(k, D) unit clutter model vectors of a clutter bank's (K, D) unit rows.

    ``k = 1``: the normalised mean of the clutter bank (the paper's clutter model).
    ``k > 1``: spherical k-means on the clutter rows (cosine similarity), initialised
    deterministically by farthest-point selection starting at the row closest to the
    mean; the inference then takes the best-matching centre per pixel.
    """
    if not 1 <= k <= bank.shape[0]:
        raise BankInputError(
            f"clutter centres (--clutter-centers): k must lie in [1, {bank.shape[0]}], the rows of the model's clutter "
            f"bank (its num_clutter); got {k}"
        )
    mean = F.normalize(bank.mean(0, keepdim=True), dim=-1)
    if k == 1:
        return mean
    chosen = [int((bank @ mean[0]).argmax())]
    best = bank @ bank[chosen[0]]  # (K,) similarity to the closest chosen centre
    for _ in range(1, k):
        nxt = int(best.argmin())
        chosen.append(nxt)
        best = torch.maximum(best, bank @ bank[nxt])
    centers = bank[chosen].clone()
    for _ in range(iterations):
        assign = (bank @ centers.T).argmax(1)  # (K,)
        # a one-hot product, not index_add_: CUDA's atomic adds would make the
        # centres (and so every pose) differ from run to run in the last bits
        members = F.one_hot(assign, k).to(bank.dtype)  # (K, k)
        sums = members.T @ bank
        count = members.sum(0)
        # An empty cluster keeps its previous centre.
        centers = torch.where((count > 0)[:, None], F.normalize(sums, dim=-1), centers)
    return centers

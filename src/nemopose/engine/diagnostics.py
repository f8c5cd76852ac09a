"""Training diagnostics: do the learned features identify the mesh vertices?

:func:`vertex_retrieval` measures what the contrastive loss trains for: at every visible
vertex of every image, the feature at the vertex's cell is compared (dot product) with
all vertex rows of the image's subtype bank; the vertex counts as retrieved at ``k``
when its own row is among the ``k`` most similar. Random features give about
``k / V_s`` (reported as ``chance_topk``).
"""

from __future__ import annotations

import torch

from ..model import vertex_cells

__all__ = ["vertex_retrieval"]


@torch.no_grad()
def vertex_retrieval(
    extractor, mesh_model, dataset, k: int = 5, batch_size: int = 8, device=None, stride: int = 8
) -> dict:
    """Top-1 / top-``k`` vertex retrieval accuracy of ``extractor`` features against the banks.

    Args:
        extractor: a :class:`~nemopose.model.FeatureExtractor` (evaluated in eval mode).
        mesh_model: the :class:`~nemopose.model.NeuralMeshModel` of the same run.
        dataset: a :class:`~nemopose.data.PreparedDataset` opened with the run's mesh type.
        k: the retrieval depth.
        device: where to extract features (default: the extractor's device).
    Returns:
        ``{'top1', 'topk', 'chance_topk', 'num_vertices'}``: accuracies over all visible
        vertices (inside the feature map), the expected top-``k`` accuracy of random
        rankings, and the number of vertices evaluated.
    """
    from ..data import collate

    if device is None:
        device = next(extractor.parameters()).device
    was_training = extractor.training
    extractor.eval()
    hits1 = hitsk = total = 0
    chance = 0.0
    try:
        for start in range(0, len(dataset), batch_size):
            batch = collate([dataset[i] for i in range(start, min(len(dataset), start + batch_size))])
            features = extractor(batch["image"].to(device)).float()  # (B, D, h, w)
            b, d, h, w = features.shape
            cells, inside = vertex_cells(batch["vertices_2d"].to(device), stride, (h, w))
            visible = batch["visible"].to(device) & inside
            f_v = torch.gather(features.flatten(2).transpose(1, 2), 1, cells[..., None].expand(-1, -1, d))  # (B, V, D)
            subtype = batch["mesh_index"].to(device)
            theta, valid = mesh_model.batch_banks(subtype, f_v.shape[1])  # (B, V, D), (B, V) on the banks' device
            sim = torch.bmm(f_v, theta.to(f_v).transpose(1, 2)).masked_fill(
                ~valid.to(device)[:, None, :], -float("inf")
            )
            own = torch.diagonal(sim, dim1=1, dim2=2)  # (B, V)
            rank = (sim > own[..., None]).sum(-1)  # rows strictly more similar than the own row
            hits1 += int((rank[visible] < 1).sum())
            hitsk += int((rank[visible] < k).sum())
            n = int(visible.sum())
            total += n
            num_rows = mesh_model.num_vertices.to(device)[subtype][:, None].expand_as(visible)[visible].double()
            chance += float((k / num_rows).clamp(max=1.0).sum())
    finally:
        extractor.train(was_training)
    if total == 0:
        raise ValueError("no visible vertex in the dataset to evaluate")
    return {"top1": hits1 / total, "topk": hitsk / total, "chance_topk": chance / total, "num_vertices": total}

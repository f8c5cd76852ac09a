"""Test helpers for pose evaluation: extra test splits for the engine's toy dataset, and
an *oracle* model whose "extractor" returns, for each toy image, the mesh's own vertex
features rendered at the image's annotated pose over a cluttered background (so the
solver must find the annotated pose)."""

import hashlib
from dataclasses import replace

import torch
import torch.nn.functional as F
from torch import nn

from nemopose.data import PreparedDataset
from nemopose.data.format import read_manifest, read_records, write_manifest, write_records
from nemopose.engine.checkpoint import TrainedNeMo
from nemopose.geometry import PascalCamera
from nemopose.model import NeuralMeshModel
from nemopose.render import render_features

D = 16


def add_test_splits(root, category="box", levels=(("test", 0), ("test_L1", 1))):
    """Copy the toy train records into test splits (same images, their own level)."""
    records = read_records(root / category / "train" / "records.jsonl")
    for split, level in levels:
        write_records(root / category / split / "records.jsonl", [replace(r, level=level) for r in records])
    manifest = read_manifest(root)
    info = manifest.categories[category]
    splits = {**info.splits, **{split: len(records) for split, _ in levels}}
    write_manifest(root, replace(manifest, categories={category: replace(info, splits=splits)}))
    return root


def _key(image: torch.Tensor) -> str:
    return hashlib.sha1((image * 255).round().to(torch.uint8).numpy().tobytes()).hexdigest()


class OracleExtractor(nn.Module):
    """Looks each image up by content and returns its precomputed feature map."""

    def __init__(self, table: dict):
        super().__init__()
        self.table = table
        self.calls = 0

    def forward(self, images):
        self.calls += images.shape[0]
        return torch.stack([self.table[_key(im)] for im in images])


def oracle_model(root) -> TrainedNeMo:
    dataset = PreparedDataset(root, "box", "train", mesh_type=None)
    meshes = dataset.meshes("multi_cuboid")
    g = torch.Generator().manual_seed(0)
    bank = NeuralMeshModel([m.num_vertices for m in meshes], feature_dim=D, num_clutter=4, generator=g)
    clutter = F.normalize(torch.randn(D, generator=g), dim=0)
    bank.clutter_features.copy_(clutter.expand(4, D))
    H, W = dataset.image_size
    table = {}
    for n, record in enumerate(dataset.records):
        sample = dataset[n]
        s = record.cad_index - 1
        f64 = lambda v: torch.tensor([v], dtype=torch.float64)  # noqa: E731
        camera = PascalCamera(
            f64(record.azimuth),
            f64(record.elevation),
            f64(record.theta),
            f64(record.distance),
            torch.tensor([record.principal], dtype=torch.float64),
            f64(record.focal),
            f64(record.viewport),
        ).scaled(1 / 8)
        vbank = bank.vertex_bank(s).double()
        rendered, mask = render_features(meshes[s].vertices.double(), meshes[s].faces, vbank, camera, (H // 8, W // 8))
        noise = torch.randn(1, D, H // 8, W // 8, generator=g, dtype=torch.float64)
        background = F.normalize(1.5 * clutter[None, :, None, None].double() + 0.6 * noise, dim=1)
        table[_key(sample["image"])] = torch.where(mask[:, None], F.normalize(rendered, dim=1), background)[0].float()
    return TrainedNeMo(
        extractor=OracleExtractor(table),
        mesh_model=bank,
        meshes=meshes,
        mesh_type="multi_cuboid",
        category="box",
        crop_size=(H, W),
        config=None,
        step=7,
        path="oracle",
    )

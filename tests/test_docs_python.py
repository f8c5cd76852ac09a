"""The README's Python API example runs as printed (on a one-step run saved as ``runs/car``)."""

import re
from pathlib import Path

import numpy as np
import pytest

from nemopose.engine import TrainConfig, train
from nemopose.engine.toydata import write_toy_dataset

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs(tmp_path, monkeypatch):
    (example,) = re.findall(r"^```python\n(.*?)^```", README.read_text(encoding="utf-8"), flags=re.S | re.M)
    root = write_toy_dataset(tmp_path / "data", 4, num_subtypes=2)
    config = TrainConfig(
        data=str(root),
        category="box",
        backbone="resnet18",
        pretrained="none",
        feature_dim=16,
        decoder_channels=(32, 16),
        batch_size=4,
        max_steps=1,
        num_workers=0,
        num_clutter=32,
        device="cpu",
        progress=False,
        checkpoint_every=0,
    )
    train(config, tmp_path / "runs" / "car")
    monkeypatch.chdir(tmp_path)
    names: dict = {}
    exec(compile(example, str(README), "exec"), names)
    assert names["features"].shape == (1, 128, 32, 84) and names["mask"].shape == (1, 32, 84)  # as its comment says
    assert names["result"].azimuth.shape == (1,)
    (pose,) = names["poses"]
    assert {"azimuth", "elevation", "theta", "distance", "subtype", "centre"} <= set(pose)
    assert np.isfinite(pose["azimuth"]) and len(pose["centre"]) == 2
    assert [(row["image"], row["object"], row["box"]) for row in names["boxed"]] == [
        (0, 0, [100, 120, 300, 260]),
        (0, 1, [350, 200, 600, 400]),
    ]


DATA_FORMAT = Path(__file__).resolve().parents[1] / "docs" / "data-format.md"


def test_data_format_example_writes_a_dataset_the_loader_and_trainer_take(tmp_path, monkeypatch):
    # photos of a made-up category with annotations in the photo's pixels (as a labelling
    # tool writes them), the box taken from the CAD mesh projected with the documented camera
    import math

    import torch
    from PIL import Image

    from nemopose.data import PreparedDataset
    from nemopose.geometry import PascalCamera
    from nemopose.mesh import cuboid_mesh

    blocks = re.findall(r"^```python\n(.*?)^```", DATA_FORMAT.read_text(encoding="utf-8"), flags=re.S | re.M)
    (example,) = [b for b in blocks if "write_category_meshes(root" in b]
    monkeypatch.chdir(tmp_path)
    cad = [
        cuboid_mesh([-0.35, -0.25, -0.55], [0.35, 0.25, 0.55], 200),
        cuboid_mesh([-0.6, -0.22, -0.3], [0.6, 0.22, 0.3], 200),
    ]
    rng = np.random.default_rng(0)
    (tmp_path / "photos").mkdir()
    annotations = {}
    for split, azimuths in (("train", [10, 60, 100, 170, 200, 250, 300, 350]), ("test", [20, 95, 190, 280])):
        annotations[split] = []
        for k, az in enumerate(azimuths):
            file = f"photos/{split}{k}.jpg"
            Image.fromarray((rng.random((240, 320, 3)) * 255).astype(np.uint8)).save(file)
            a = dict(
                file=file,
                azimuth_deg=float(az),
                elevation_deg=10.0,
                theta_deg=-5.0,
                distance=6.0,
                focal=1.0,
                viewport=200.0,
                principal=[150.0 + k, 125.0],
                cad_index=1 + k % 2,
            )
            f64 = lambda v: torch.tensor([float(v)], dtype=torch.float64)  # noqa: E731
            camera = PascalCamera(
                f64(math.radians(az)),
                f64(math.radians(10.0)),
                f64(math.radians(-5.0)),
                f64(6.0),
                torch.tensor([a["principal"]], dtype=torch.float64),
                f64(1.0),
                f64(200.0),
            )
            xy = camera.to_pixels(cad[a["cad_index"] - 1].vertices.double())[0, :, :2]
            a["box"] = [*xy.min(0).values.tolist(), *xy.max(0).values.tolist()]
            annotations[split].append(a)
    names = {"annotations": annotations, "cad": cad}
    exec(compile(example, str(DATA_FORMAT), "exec"), names)

    root = tmp_path / "data" / "mine"
    for split, count in (("train", 8), ("test", 4)):
        ds = PreparedDataset(root, "speaker", split, mesh_type="multi_cuboid")
        assert len(ds) == count and ds.image_size == (96, 128)
        for n in range(count):
            sample = ds[n]
            x1, y1, x2, y2 = sample["box"].tolist()
            xy = sample["vertices_2d"][sample["visible"]]
            # the cuboid fits the CAD box (99 %), so its visible vertices lie in the box
            assert len(xy) > 10 and (xy[:, 0] >= x1 - 1).all() and (xy[:, 0] <= x2 + 1).all()
            assert (xy[:, 1] >= y1 - 1).all() and (xy[:, 1] <= y2 + 1).all()
            # the crop rule: every object as at distance 5, the principal point at the crop centre
            assert sample["focal"] == pytest.approx(6.0 / 5) and sample["principal"].tolist() == [64.0, 48.0]
    seen = PreparedDataset(root, "speaker", "train_seen", mesh_type=None)
    assert [math.degrees(r.azimuth) for r in seen.records] == pytest.approx([10, 170, 200, 350])
    unseen = PreparedDataset(root, "speaker", "test_unseen", mesh_type=None)
    assert [math.degrees(r.azimuth) for r in unseen.records] == pytest.approx([95, 280])
    # and a model trains on it
    config = TrainConfig(
        data=str(root),
        category="speaker",
        backbone="resnet18",
        pretrained="none",
        feature_dim=16,
        decoder_channels=(32, 16),
        batch_size=4,
        max_steps=1,
        num_workers=0,
        num_clutter=32,
        remove_near_pix=12.0,
        device="cpu",
        progress=False,
    )
    assert train(config, tmp_path / "run").step == 1

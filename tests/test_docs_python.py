"""The README's Python API example runs as printed (on a one-step run saved as ``runs/car``)."""

import re
from pathlib import Path

import numpy as np

from nemopose.engine import TrainConfig, train
from nemopose.engine.toydata import write_toy_dataset

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs(tmp_path, monkeypatch):
    (example,) = re.findall(r"^```python\n(.*?)^```", README.read_text(encoding="utf-8"), flags=re.S | re.M)
    root = write_toy_dataset(tmp_path / "data", 4, num_subtypes=2)
    config = TrainConfig(
        data=str(root), category="box", backbone="resnet18", pretrained="none", feature_dim=16, decoder_channels=(32, 16),
        batch_size=4, max_steps=1, num_workers=0, num_clutter=32, device="cpu", progress=False, checkpoint_every=0,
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

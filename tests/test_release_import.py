"""``nemopose import release``: the published release's checkpoints, written here in their
exact format (docs/release-models.md), read back, checked and turned into nemopose runs."""

import argparse
import functools
import math

import pytest
import torch
import torch.nn.functional as F
import torchvision

from nemopose.engine.checkpoint import CheckpointError, load_for_inference
from nemopose.engine.release import import_release, read_release_checkpoint
from nemopose.mesh import Mesh, make_cuboids, read_off, write_off
from nemopose.model.release import ReleaseFeatureExtractor

# The release network's decoder, as documented: (name, conv input, middle, output channels).
DECODER = (("upsample0", 2048, 1024, 1024), ("upsample1", 2048, 1024, 512), ("upsample2", 1024, 512, 256))
TRUNK = {"conv1.": "net.extractor.0.", "bn1.": "net.extractor.1.", "layer1.": "net.extractor.4.",
         "layer2.": "net.extractor.5.", "layer3.": "net.extractor1.", "layer4.": "net.extractor2."}  # fmt: skip


def _bn(prefix, n, gen, make):
    return {f"{prefix}.weight": make((n,), 1.0, 0.1), f"{prefix}.bias": make((n,), 0.0, 0.1),
            f"{prefix}.running_mean": make((n,), 0.0, 0.1), f"{prefix}.running_var": make((n,), 1.0, 0.1).abs() + 0.5,
            f"{prefix}.num_batches_tracked": torch.tensor(0)}  # fmt: skip


def release_state(seed: int | None = 0) -> dict:
    return dict(_release_state(seed))


@functools.cache
def _release_state(seed: int | None) -> dict:
    """A release ``state`` dict written from the documented layout: a torchvision ResNet50
    renamed (conv1 -> net.extractor.0, bn1 -> .1, layer1 -> .4, layer2 -> .5, layer3 ->
    net.extractor1, layer4 -> net.extractor2), the three doubleconv stages with biased
    convolutions, and out_layer (128, 256) + bias, every key prefixed ``module.``.

    ``seed`` None: constant tensors expanded from one value (right keys and shapes, a tiny
    file) for the tests that do not run the network."""
    gen = torch.Generator().manual_seed(seed or 0)

    def make(shape, mean, sd):
        if seed is None:
            return torch.full((), float(mean)).expand(shape)
        return mean + sd * torch.randn(shape, generator=gen)

    state = {}
    trunk = torchvision.models.resnet50(weights=None).state_dict()
    for key, value in trunk.items():
        if key.startswith("fc."):
            continue
        new = next(v + key[len(k) :] for k, v in TRUNK.items() if key.startswith(k))
        if value.is_floating_point():
            if key.endswith("running_var"):
                value = make(value.shape, 1.0, 0.1).abs() + 0.5
            elif key.endswith(("running_mean", "bias")):
                value = make(value.shape, 0.0, 0.05)
            elif value.dim() == 1:  # BN weight
                value = make(value.shape, 1.0, 0.1)
            else:  # a convolution: He-like scale keeps the activations finite through 50 layers
                value = make(value.shape, 0.0, math.sqrt(1.0 / value[0].numel()))
        state[new] = value
    for name, cin, mid, cout in DECODER:
        p = f"net.{name}.doubleconv"
        state[f"{p}.0.weight"] = make((mid, cin, 3, 3), 0.0, math.sqrt(1.0 / (cin * 9)))
        state[f"{p}.0.bias"] = make((mid,), 0.0, 0.05)
        state.update(_bn(f"{p}.1", mid, gen, make))
        state[f"{p}.3.weight"] = make((cout, mid, 3, 3), 0.0, math.sqrt(1.0 / (mid * 9)))
        state[f"{p}.3.bias"] = make((cout,), 0.0, 0.05)
        state.update(_bn(f"{p}.4", cout, gen, make))
    state["out_layer.weight"] = make((128, 256), 0.0, 0.1)
    state["out_layer.bias"] = make((128,), 0.0, 1.0)
    return {"module." + k: v for k, v in state.items()}


def release_file(path, state, memory, **args) -> None:
    """``torch.save`` of the release's checkpoint dict."""
    flags = dict(d_feature=128, num_noise=5, max_group=512, T=0.07, weight_noise=0.005, distance_thr=48,
                 type_="car", mesh_d="multi", backbone="resnetext")  # fmt: skip
    flags.update(args)
    torch.save({"state": state, "memory": memory, "timestamp": 1600000000, "args": argparse.Namespace(**flags)}, path)


def reference_forward(state: dict, images: torch.Tensor) -> torch.Tensor:
    """The release's network written out from its documentation: torchvision's ResNet50
    trunk under the documented names, then the decoder and out_layer as plain functions."""
    s = {k[len("module.") :]: v.float() for k, v in state.items()}
    trunk = torchvision.models.resnet50(weights=None)
    back = {}
    for key in trunk.state_dict():
        if key.startswith("fc."):
            back[key] = trunk.state_dict()[key]
            continue
        back[key] = next(s[v + key[len(k) :]] for k, v in TRUNK.items() if key.startswith(k))
    trunk.load_state_dict(back)
    trunk.eval()
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    x = (images - mean) / std
    x = trunk.maxpool(trunk.relu(trunk.bn1(trunk.conv1(x))))
    x1 = trunk.layer2(trunk.layer1(x))
    x2 = trunk.layer3(x1)
    x3 = trunk.layer4(x2)

    def double(name, x):
        p = f"net.{name}.doubleconv"
        for conv, bn in ((0, 1), (3, 4)):
            x = F.conv2d(x, s[f"{p}.{conv}.weight"], s[f"{p}.{conv}.bias"], padding=1)
            x = F.batch_norm(
                x,
                s[f"{p}.{bn}.running_mean"],
                s[f"{p}.{bn}.running_var"],
                s[f"{p}.{bn}.weight"],
                s[f"{p}.{bn}.bias"],
                training=False,
                eps=1e-5,
            )
            x = F.relu(x)
        return x

    def up(name, coarse, skip):
        u = F.interpolate(coarse, scale_factor=2, mode="bilinear", align_corners=True)
        return double(name, torch.cat([skip, u], dim=1))

    y = up("upsample2", up("upsample1", double("upsample0", x3), x2), x1)
    f = torch.einsum("dc,bchw->bdhw", s["out_layer.weight"], y)  # the test-time rule: no bias
    return f / f.norm(dim=1, keepdim=True)


def unit_rows(n, generator, d=128):
    return F.normalize(torch.randn(n, d, generator=generator), dim=1)


@pytest.fixture(scope="module")
def cad_and_meshes(tmp_path_factory):
    """A class's CAD folder of two box-like models, and the release's cuboids of it."""
    root = tmp_path_factory.mktemp("release")
    cad = root / "CAD" / "car"
    cad.mkdir(parents=True)
    gen = torch.Generator().manual_seed(1)
    for k, size in ((1, (0.4, 0.98, 0.35)), (2, (0.45, 1.15, 0.42))):
        v = (torch.rand(400, 3, generator=gen, dtype=torch.float64) - 0.5) * torch.tensor(size, dtype=torch.float64)
        v[:, 2] += size[2] / 2
        write_off(Mesh(v, torch.tensor([[0, 1, 2]])), cad / f"{k:02d}.off")
    multi = root / "CAD_multi" / "car"
    make_cuboids(cad, multi, mode="multi", rule="release")
    single = root / "CAD_single" / "car"
    make_cuboids(cad, single, mode="single", rule="release")
    return root, cad, multi, single


def test_the_imported_network_equals_the_documented_architecture(tmp_path):
    state = release_state(seed=0)
    path = tmp_path / "saved_model_car_799.pth"
    release_file(path, state, [unit_rows(3000, torch.Generator().manual_seed(0))])
    release = read_release_checkpoint(path)
    net = ReleaseFeatureExtractor(pretrained="none", progress=False)
    net.load_state_dict(release.extractor_state)
    net.eval()
    images = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        ours = net(images)
        theirs = reference_forward(state, images)
    assert ours.shape == (2, 128, 8, 12)
    assert torch.allclose(ours, theirs, atol=1e-5, rtol=0)
    # the bias is the release's training-time rule: applying it would change the features
    assert not torch.allclose(
        F.normalize(theirs * 0 + net.out_layer.bias.view(1, -1, 1, 1) + theirs, dim=1), theirs, atol=1e-3
    )


def test_import_writes_a_run_that_nemopose_loads(tmp_path, cad_and_meshes):
    _, _, multi, _ = cad_and_meshes
    counts = [read_off(multi / f"{k:02d}.off").num_vertices for k in (1, 2)]
    gen = torch.Generator().manual_seed(3)
    memory = [unit_rows(n + 2560, gen) for n in counts]
    path = tmp_path / "saved_model_car_799.pth"
    release_file(path, release_state(seed=None), memory)
    run = tmp_path / "run"
    written = import_release(path, run, category="car", mesh_type="multi_cuboid", meshes_dir=multi)
    assert written == run / "checkpoints" / "step_00000000.pt"
    trained = load_for_inference(run)
    assert trained.category == "car" and trained.mesh_type == "multi_cuboid" and trained.crop_size == (256, 672)
    assert trained.config.backbone == "resnet50-release"
    for k, n in enumerate(counts):
        assert torch.equal(trained.mesh_model.vertex_bank(k), memory[k][:n])
        assert torch.equal(trained.meshes[k].faces, read_off(multi / f"{k + 1:02d}.off").faces)
        assert torch.equal(trained.clutter_by_subtype[k], memory[k][n:])  # each subtype keeps its own clutter bank
    from nemopose.eval import build_solver
    from nemopose.pose import PoseConfig

    solver = build_solver(trained, PoseConfig(), torch.device("cpu"))  # the clutter model of each subtype's mesh
    means = torch.stack([F.normalize(memory[k][n:].mean(0, keepdim=True), dim=1) for k, n in enumerate(counts)])
    torch.testing.assert_close(solver.clutter, means)
    import json

    provenance = json.loads((run / "provenance.json").read_text())
    assert provenance["release_args"]["num_noise"] == 5 and provenance["release_args"]["type_"] == "car"
    assert len(provenance["sha256"]) == 64 and provenance["source"].endswith("saved_model_car_799.pth")


def _tiny(tmp_path, multi, name="x.pth", memory=None, state=None, **args):
    counts = [read_off(multi / f"{k:02d}.off").num_vertices for k in (1, 2)]
    gen = torch.Generator().manual_seed(4)
    memory = memory if memory is not None else [unit_rows(n + 2560, gen) for n in counts]
    path = tmp_path / name
    release_file(path, release_state(seed=None) if state is None else state, memory, **args)
    return path, counts, memory


def test_import_refuses_a_run_folder_another_process_writes(tmp_path, cad_and_meshes):
    from lock_holder import hold_in_another_process, stop

    _, _, multi, _ = cad_and_meshes
    path, _, _ = _tiny(tmp_path, multi)
    holder = hold_in_another_process(tmp_path / "run")  # e.g. a training into it
    try:
        with pytest.raises(CheckpointError, match=rf"run is being written by process {holder.pid} on "):
            import_release(path, tmp_path / "run", category="car", mesh_type="multi_cuboid", meshes_dir=multi)
        assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [".lock"]
    finally:
        stop(holder)


def test_refusals_name_the_file_and_the_key(tmp_path, cad_and_meshes):
    _, _, multi, single = cad_and_meshes
    run = tmp_path / "run"
    imp = lambda p, **kw: import_release(
        p, run, **{**dict(category="car", mesh_type="multi_cuboid", meshes_dir=multi), **kw}
    )
    # a pickled object other than the Namespace: here one that would run a command when unpickled
    marker = tmp_path / "pwned"

    class Attack:
        def __reduce__(self):
            import os

            return (os.system, (f"touch {marker}",))

    path = tmp_path / "evil.pth"
    torch.save({"state": {}, "memory": [], "args": Attack()}, path)
    with pytest.raises(CheckpointError, match=r"evil.pth: holds a pickled object of type (posix|os).system"):
        imp(path)
    assert not marker.exists()
    # a zip that is not a torch archive, and not a zip at all
    import zipfile

    with zipfile.ZipFile(tmp_path / "zip.pth", "w") as z:
        z.writestr("hello.txt", "hi")
    with pytest.raises(CheckpointError, match=r"zip.pth: not a torch checkpoint: a zip archive, but not one torch"):
        imp(tmp_path / "zip.pth")
    (tmp_path / "text.pth").write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match=r"text.pth: not a torch checkpoint"):
        imp(tmp_path / "text.pth")
    # a missing key, a wrong shape, a key without the DataParallel prefix, an unknown layer
    state = release_state(seed=None)
    for change, pattern in (
        (
            lambda s: s.pop("module.net.upsample1.doubleconv.3.weight"),
            r"'state.module.net.upsample1.doubleconv.3.weight' missing",
        ),
        (
            lambda s: s.__setitem__("module.out_layer.weight", torch.zeros(64, 256)),
            r"'state.module.out_layer.weight': expected shape \(128, 256\); got \(64, 256\)",
        ),
        (
            lambda s: s.__setitem__("net.extra", torch.zeros(1)),
            r"'state.net.extra': expected every key to start with 'module.'",
        ),
        (lambda s: s.__setitem__("module.net.extra", torch.zeros(1)), r"'state.module.net.extra' is not a layer"),
    ):
        broken = dict(state)
        change(broken)
        path, _, _ = _tiny(tmp_path, multi, "broken.pth", state=broken)
        with pytest.raises(CheckpointError, match=pattern):
            imp(path)
    # memory: a bank whose vertex rows are not the mesh's vertex count, one bank too few, rows not unit, NaN
    path, counts, memory = _tiny(tmp_path, multi)
    gen = torch.Generator().manual_seed(5)
    for bad, pattern in (
        (
            [memory[0], unit_rows(counts[1] + 2560 + 7, gen)],
            rf"'memory\[1\]' has {counts[1] + 2567} rows, i.e. {counts[1] + 7} vertex rows .*02.off has {counts[1]} "
            rf"vertices",
        ),
        ([memory[0]], r"'memory' holds 1 feature banks but .* holds 2 multi_cuboid meshes"),
        ([memory[0] * 2, memory[1]], r"'memory\[0\]': row 0 has norm 2"),
        ([memory[0], torch.full_like(memory[1], float("nan"))], r"'memory\[1\]': holds non-finite values"),
    ):
        path, _, _ = _tiny(tmp_path, multi, "bad_memory.pth", memory=bad)
        with pytest.raises(CheckpointError, match=pattern):
            imp(path)
    # the flags' category and mesh kind must be those asked for
    path, _, _ = _tiny(tmp_path, multi, "bus.pth", type_="bus")
    with pytest.raises(CheckpointError, match=r"'args.type_' says category 'bus', not 'car'"):
        imp(path)
    path, _, _ = _tiny(tmp_path, multi, "single.pth", mesh_d="single")
    with pytest.raises(CheckpointError, match=r"'args.mesh_d' says 'single' cuboids, not multi_cuboid"):
        imp(path)
    # a SingleCuboid model needs the single folder
    path, _, _ = _tiny(tmp_path, multi, "ok.pth", mesh_d="single")
    with pytest.raises(CheckpointError, match=r"a SingleCuboid model has one mesh"):
        imp(path, mesh_type="single_cuboid", meshes_dir=multi)
    assert not (run / "checkpoints").exists()  # nothing was written by any refusal


def test_cad_models_give_the_release_meshes(tmp_path, cad_and_meshes):
    _, cad, multi, single = cad_and_meshes
    count = read_off(single / "01.off").num_vertices
    gen = torch.Generator().manual_seed(6)
    path = tmp_path / "s.pth"
    release_file(path, release_state(seed=None), [unit_rows(count + 2560, gen)], mesh_d="single")
    run = tmp_path / "run"
    import_release(path, run, category="car", mesh_type="single_cuboid", cad_dir=cad)
    made = read_off(run / "meshes" / "01.off")
    assert torch.equal(made.vertices, read_off(single / "01.off").vertices)
    assert load_for_inference(run).meshes[0].num_vertices == count


def _vertex_features(vertices: torch.Tensor, d: int = 128) -> torch.Tensor:
    """A unit feature per 3D point, a smooth function of where it is: rows that tell the
    vertices apart by position, so a permuted bank cannot explain a rendering."""
    gen = torch.Generator().manual_seed(7)
    w1 = torch.randn(3, 64, generator=gen, dtype=torch.float64) * 4.0
    w2 = torch.randn(128, d, generator=gen, dtype=torch.float64)
    h = torch.cat([torch.sin(vertices.double() @ w1), torch.cos(vertices.double() @ w1)], dim=1)
    return F.normalize(h @ w2, dim=1).float()


def test_bank_rows_land_on_their_vertices(tmp_path, cad_and_meshes):
    """Features rendered at a known pose from the test's own copy of the release's mesh
    (its documented rule) and vertex features are solved back to that pose by the imported
    model: the bank rows sit on the vertices the release's files order them by."""
    from nemopose.eval import build_solver
    from nemopose.eval.metrics import pose_errors
    from nemopose.geometry import PascalCamera
    from nemopose.mesh import fit_box_release
    from nemopose.pose import PoseConfig
    from nemopose.render import render_features
    from test_mesh_cuboid import _release_reference

    _, cad, multi, _ = cad_and_meshes
    gen = torch.Generator().manual_seed(8)
    memory = []
    for k in (1, 2):
        mesh = read_off(multi / f"{k:02d}.off", dtype=torch.float64)
        memory.append(torch.cat([_vertex_features(mesh.vertices), unit_rows(2560, gen)]))
    path = tmp_path / "saved_model_car_799.pth"
    release_file(path, release_state(seed=None), memory)
    import_release(path, tmp_path / "run", category="car", mesh_type="multi_cuboid", meshes_dir=multi)
    trained = load_for_inference(tmp_path / "run")
    solver = build_solver(trained, PoseConfig(), torch.device("cpu"))

    truth = [
        torch.tensor([v], dtype=torch.float64) for v in (math.radians(40.0), math.radians(15.0), math.radians(5.0))
    ]
    f64 = lambda *v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    camera = PascalCamera(
        *truth, distance=f64(5.0), principal=f64([336.0, 128.0]), focal=f64(1.0), viewport=f64(3000.0)
    )
    for subtype in (0, 1):
        box = fit_box_release(read_off(cad / f"{subtype + 1:02d}.off", dtype=torch.float64).vertices)
        verts, faces = _release_reference(box[0], box[1])  # the test's own mesh, not the imported one
        rendered, mask = render_features(verts, faces, _vertex_features(verts).double(), camera.scaled(1 / 8), (32, 84))
        background = F.normalize(torch.randn(1, 128, 32, 84, generator=gen, dtype=torch.float64), dim=1)
        features = F.normalize(torch.where(mask[:, None], rendered, background), dim=1).float()
        result = solver.solve(features, torch.tensor([[336.0, 128.0]]), 1.0, 3000.0, subtype=torch.tensor([subtype]))
        error = pose_errors((result.azimuth, result.elevation, result.theta), truth)
        assert math.degrees(float(error[0])) < 2.0, (subtype, math.degrees(float(error[0])))


def test_the_commands_import_a_release_model_and_evaluate_it(tmp_path, cad_and_meshes):
    """``nemopose cuboid --rule release``, ``nemopose import release`` and ``nemopose evaluate``
    of the imported run, end to end (on a toy split of the car's crop size)."""
    from click.testing import CliRunner

    from nemopose.cli import main
    from nemopose.engine.toydata import write_toy_dataset

    _, cad, _, _ = cad_and_meshes
    runner = CliRunner()
    result = runner.invoke(main, ["cuboid", "--cad", str(cad), "--out", str(tmp_path / "multi"), "--rule", "release"])
    assert result.exit_code == 0, result.output
    counts = [read_off(tmp_path / "multi" / f"{k:02d}.off").num_vertices for k in (1, 2)]
    gen = torch.Generator().manual_seed(9)
    path = tmp_path / "saved_model_car_799.pth"
    release_file(path, release_state(seed=None), [unit_rows(n + 2560, gen) for n in counts])
    args = [
        "import",
        "release",
        str(path),
        "--category",
        "car",
        "--mesh",
        "multi_cuboid",
        "--out",
        str(tmp_path / "run"),
    ]
    result = runner.invoke(main, args)  # neither --meshes nor --cad
    assert (
        result.exit_code == 2
        and "give the release's cuboid meshes (--meshes) or the class's CAD models" in result.output
    )
    result = runner.invoke(main, args + ["--meshes", str(tmp_path / "multi")])
    assert result.exit_code == 0, result.output
    assert "next: nemopose evaluate --checkpoint" in result.output
    result = runner.invoke(
        main,
        args[:3]
        + [
            "--category",
            "bus",
            "--mesh",
            "multi_cuboid",
            "--out",
            str(tmp_path / "r2"),
            "--meshes",
            str(tmp_path / "multi"),
        ],
    )
    assert result.exit_code == 1 and "'args.type_' says category 'car', not 'bus'" in result.output

    data = write_toy_dataset(tmp_path / "data", 2, crop_size=(256, 672), category="car", num_subtypes=2)
    result = runner.invoke(
        main,
        [
            "evaluate",
            "--checkpoint",
            str(tmp_path / "run"),
            "--data",
            str(data),
            "--splits",
            "train",
            "--out",
            str(tmp_path / "eval"),
            "--init-samples",
            "1",
            "--steps",
            "1",
            "--no-progress",
            "--num-workers",
            "0",
            "--device",
            "cpu",
        ],
    )
    assert result.exit_code == 0, result.output
    assert (tmp_path / "eval" / "metrics.json").is_file() and "car train.given: solved 2" in result.output

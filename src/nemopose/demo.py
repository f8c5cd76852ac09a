"""``nemopose demo``: the paper's experiments, end to end, on the embedded synthetic benchmark.

Stages (each one's outputs are reused when they are already complete, so an interrupted
demo resumes where it stopped)::

    <out>/data/                       the synthetic benchmark (nemopose synth)
    <out>/runs/<category>/nemo-<mesh>[-seen]/   NeMo training runs (train / train_seen)
    <out>/runs/baseline[-seen]/<category>/      pose-as-classification baselines
    <out>/runs/starmap[-seen]/starmap/          the StarMap keypoint baseline
    <out>/eval/<model>/               predictions, metrics.json, table.md per model
    <out>/figures/                    figure panels (overlay, occluder map, loss landscape)
    <out>/results.md, results.json    Tables 1 and 3 (and 4, 5 with --ablations)

Everything is ordinary library calls (the same ones ``nemopose synth``, ``train``,
``baseline train``, ``evaluate`` and ``visualize`` make), so every number in the tables
can be reproduced stage by stage from the command line.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

import click

from .locks import FolderLock

if TYPE_CHECKING:
    from .pose import PoseConfig

__all__ = ["DemoSettings", "PRESETS", "run_demo"]

#: NeMo's meshes: the cuboids, and the CAD models (the benchmark's subtype meshes: the paper's "NeMo" row,
#: trained with ``paper_rows`` only)
MESH_TYPES = ("multi_cuboid", "single_cuboid", "cad")
CUBOID_MESH_TYPES = ("multi_cuboid", "single_cuboid")
TEST_SPLITS = ("test", "test_L1", "test_L2", "test_L3")
VIEW_SPLITS = ("test_seen", "test_unseen")
INIT_ABLATION = (144, 72, 36, 12, 6, 1)


@dataclass(frozen=True)
class DemoSettings:
    """Sizes of one demo run (see :data:`PRESETS`)."""

    categories: tuple[str, ...]
    """Synthetic categories to use."""
    n_train: int
    """Training images per category."""
    n_test: int
    """Test images per category (each also at occlusion levels L1-L3)."""
    image_scale: float
    """Resolution relative to PASCAL3D+ (``nemopose synth --image-scale``)."""
    cuboid_vertices: int = 1000
    """Target vertices of the cuboid meshes; at a reduced image scale fewer vertices keep
    the paper's ratio of vertices to feature-map cells (~1000 per 32 x 84)."""
    backbone: str = "resnet18"
    """Backbone of NeMo and of the baseline."""
    decoder_channels: tuple[int, ...] = ()
    """Widths of NeMo's two decoder stages (empty: the backbone's default, 256 / 128 for
    ResNet18); narrower ones train faster on a CPU."""
    nemo_epochs: int = 20
    """NeMo-MultiCuboid training epochs (and NeMo-SingleCuboid's and NeMo's (CAD meshes) without
    ``single_from_multi``)."""
    baseline_epochs: int = 20
    """Training epochs of the baselines (Res18-Specific and StarMap: the same budget)."""
    single_from_multi: bool = False
    """Start NeMo-SingleCuboid and NeMo (CAD meshes) from the trained MultiCuboid backbone
    (``--init-from``) and fine-tune them for ``single_epochs``, instead of training them from
    scratch: on two CPU cores this buys the main model most of the budget."""
    single_epochs: int = 0
    """Fine-tuning epochs of NeMo-SingleCuboid and NeMo (CAD) with ``single_from_multi``."""
    seen_epochs: int = 0
    """Epochs of the NeMo-MultiCuboid and baseline runs on ``train_seen`` (0: as on ``train``)."""
    batch_size: int = 16
    """Training batch."""
    lr: float = 1e-3
    """Adam learning rate (from scratch: higher than the paper's fine-tuning 1e-4)."""
    occluder_patches: float = 0.0
    """Chance per training image of occlusion augmentation (patches of another training
    image over the object), the same for NeMo and the baseline; 0 as in the paper."""
    init_samples: int = 144
    """Initial poses scored by the solver."""
    pose_steps: int = 300
    """Adam steps of the pose refinement."""
    viewpoint_experiment: bool = True
    """Also train on the seen poses only and test on seen / unseen (Table 3)."""
    figures: int = 3
    """Images drawn as figure panels."""
    seed: int = 0
    """Master seed of the benchmark and the training runs."""
    photos: str = ""
    """Photographs for the benchmark's backgrounds and occluder fills (``SynthConfig.photos``:
    ``"bundled"`` or a folder); empty: procedural textures."""

    def to_json(self) -> dict:
        out = asdict(self)
        if not out["photos"]:  # newer than the first releases: unused, it leaves their stage markers valid
            del out["photos"]
        return out


PRESETS: dict[str, DemoSettings] = {
    # about 15 minutes on two CPU cores
    "default": DemoSettings(
        categories=("car",),
        n_train=1200,
        n_test=100,
        image_scale=0.25,
        cuboid_vertices=480,
        nemo_epochs=5,
        baseline_epochs=5,
        decoder_channels=(128, 64),
        single_from_multi=True,
        single_epochs=1,
        seen_epochs=2,
    ),
    # about 30 minutes on two CPU cores: twice the training of "default", three times the
    # test images (narrower confidence intervals)
    "long": DemoSettings(
        categories=("car",),
        n_train=1200,
        n_test=300,
        image_scale=0.25,
        cuboid_vertices=480,
        nemo_epochs=10,
        baseline_epochs=10,
        decoder_channels=(128, 64),
        single_from_multi=True,
        single_epochs=2,
        seen_epochs=4,
    ),
    # about 3 minutes on two CPU cores: the same pipeline, smaller
    "quick": DemoSettings(
        categories=("car",),
        n_train=300,
        n_test=20,
        image_scale=0.25,
        cuboid_vertices=480,
        nemo_epochs=2,
        baseline_epochs=2,
        single_from_multi=True,
        single_epochs=1,
        seen_epochs=1,
        pose_steps=100,
        figures=1,
    ),
    # seconds: only proves the pipeline runs (the CI smoke test)
    "smoke": DemoSettings(
        categories=("car",),
        n_train=8,
        n_test=4,
        image_scale=0.125,
        cuboid_vertices=60,
        nemo_epochs=1,
        baseline_epochs=1,
        batch_size=4,
        init_samples=12,
        pose_steps=3,
        figures=1,
        single_from_multi=True,
        single_epochs=1,
    ),
}


def _nemo_steps(preset: str) -> int:
    from .engine.batches import steps_per_epoch

    s = PRESETS[preset]
    return steps_per_epoch(s.n_train, s.batch_size) * s.nemo_epochs


# What a preset's tables can and cannot show; printed with its results (not part of the
# settings, so it never invalidates finished stages).
PRESET_NOTES: dict[str, str] = {
    "quick": f"These models trained for only {_nemo_steps('quick')} NeMo-MultiCuboid steps (the default preset: "
    f"{_nemo_steps('default')}), too few to be accurate: the tables show the pipeline and the layout of its outputs, "
    "not how the methods compare (run the default preset for that).",
    "smoke": "Toy sizes: these numbers only show that the pipeline runs.",
}


class _Stages:
    """Runs named stages once: a stage whose marker holds the same settings is skipped."""

    def __init__(self, out: Path, settings: dict, echo: Callable[[str], None]):
        # compared with the JSON read back from a marker, so normalise it the same way
        self.out, self.settings, self.echo = out, json.loads(json.dumps(settings)), echo
        self.marker_dir = out / ".stages"
        self.marker_dir.mkdir(parents=True, exist_ok=True)
        self.start = time.perf_counter()

    def run(self, name: str, fn: Callable[[], object], outputs: Sequence[Path] = ()) -> None:
        """Run ``fn`` unless its marker holds the same settings and every path of
        ``outputs`` (what the stage writes) still exists; a deleted output reruns it."""
        from .data.format import atomic_write_text

        marker = self.marker_dir / f"{name}.json"
        if (
            marker.is_file()
            and json.loads(marker.read_text()).get("settings") == self.settings
            and all(Path(p).exists() for p in outputs)
        ):
            self.echo(f"[{self._clock()}] {name}: done earlier, reused")
            return
        self.echo(f"[{self._clock()}] {name} ...")
        t0 = time.perf_counter()
        fn()
        atomic_write_text(marker, json.dumps({"settings": self.settings, "seconds": time.perf_counter() - t0}) + "\n")
        self.echo(f"[{self._clock()}] {name}: finished in {time.perf_counter() - t0:.0f} s")

    def _clock(self) -> str:
        s = int(time.perf_counter() - self.start)
        return f"{s // 60:02d}:{s % 60:02d}"


def _epochs(settings: DemoSettings, split: str, epochs: int) -> int:
    """``epochs``, or ``seen_epochs`` for runs on ``train_seen`` when that is set."""
    return settings.seen_epochs if split == "train_seen" and settings.seen_epochs else epochs


def _training(settings: DemoSettings, split: str, epochs: int, device: str, deterministic: bool) -> dict:
    """The training settings that the demo's NeMo and baseline runs share."""
    return dict(
        split=split,
        backbone=settings.backbone,
        pretrained="none",
        epochs=epochs,
        batch_size=settings.batch_size,
        lr=settings.lr,
        lr_schedule="cosine",
        augment="photometric",
        occluder_patches=settings.occluder_patches,
        seed=settings.seed,
        device=device,
        deterministic=deterministic,
        num_workers=1,
        checkpoint_every=0,
        checkpoint_epochs=max(1, epochs // 3),
    )


def _nemo_config(
    settings: DemoSettings,
    data: Path,
    category: str,
    mesh: str,
    split: str,
    device: str,
    init_from: str = "",
    deterministic: bool = False,
):
    from .engine.config import PRESETS as TRAIN_PRESETS

    epochs = settings.single_epochs if init_from else _epochs(settings, split, settings.nemo_epochs)
    return replace(
        TRAIN_PRESETS["cpu-quick"],
        **_training(settings, split, epochs, device, deterministic),
        data=str(data),
        category=category,
        mesh_type=mesh,
        decoder_channels=tuple(settings.decoder_channels),
        init_from=init_from,
        # "remove near" is 48 pixels at PASCAL3D+ resolution
        remove_near_pix=48.0 * settings.image_scale,
        progress=True,
    )


def _baseline_overrides(settings: DemoSettings, split: str, device: str, deterministic: bool = False) -> dict:
    return _training(settings, split, _epochs(settings, split, settings.baseline_epochs), device, deterministic)


#: StarMap's own settings in the demo (BaselineConfig fields): the decoder's narrow head, the
#: canonical-coordinate and depth loss weighted 10 times, batches of 4 (the same epochs, four times
#: the steps), per-axis canonical scales and the RANSAC alignment (each chosen on the L0 images of an
#: independent draw, never on the demo's own test images or on L1-L3; docs/demo-experiments.md).
STARMAP_SETTINGS = dict(
    head_channels=(128, 64, 64), feature_weight=10.0, batch_size=4, canonical_scale="per_axis", alignment="ransac"
)


def _starmap_overrides(settings: DemoSettings, split: str, device: str, deterministic: bool = False) -> dict:
    """StarMap's training: the baseline's (the same budget, epochs x images), and its own settings."""
    return dict(_baseline_overrides(settings, split, device, deterministic), **STARMAP_SETTINGS)


def _model_names(backbone: str) -> dict[str, str]:
    from .backbones import backbone_label

    baseline = f"{backbone_label(backbone)}-Specific"  # Res18-Specific
    return {
        "multi_cuboid": "NeMo-MultiCuboid",
        "single_cuboid": "NeMo-SingleCuboid",
        "cad": "NeMo",
        "baseline": baseline,
        "starmap": "StarMap",
    }


def _read_metrics(eval_dir: Path) -> dict:
    path = eval_dir / "metrics.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def _metrics_table(models: dict, levels) -> str:
    """Markdown table of class means; ``models``: name -> metrics.json model entry."""
    from .eval.metrics import PoseMetrics, table1_markdown

    means = {
        name: {
            split: PoseMetrics.from_json(cats["mean"], f"{name} {split}")
            for split, cats in by_split.items()
            if "mean" in cats
        }
        for name, by_split in models.items()
    }
    return table1_markdown(means, levels=levels)


def _occluder_table(models: dict) -> list[str]:
    """The NeMo models' occluder localisation at L1-L3 (``[]`` when none has it)."""
    from .eval.metrics import PoseMetrics, occluder_table_markdown

    means = {
        name: {
            split: PoseMetrics.from_json(cats["mean"], f"{name} {split}")
            for split, cats in by.items()
            if "mean" in cats
        }
        for name, by in models.items()
    }
    table = occluder_table_markdown(means)
    if not table:
        return []
    return [
        "\nOccluder localisation at L1-L3, in percent: IoU, precision and recall of the predicted occluder map (where "
        "the clutter model wins inside the mesh's silhouette at the prediction) against the truly occluded part of "
        "the object, and the share of that part where the clutter model wins at the true pose:\n",
        table,
    ]


#: The evaluation folders of the tables' models (``<out>/eval/<key>[-seen]``), in the paper's
#: order; a key less its ``nemo-`` is the model's key of :func:`_model_names`.
TABLE_MODELS = ("baseline", "starmap", "nemo-cad", "nemo-multi_cuboid", "nemo-single_cuboid")


def _differences(out: Path, names: dict, models, suffix: str, splits, labels) -> tuple[str, dict]:
    """Each other model's Acc pi/6 minus the classification baseline's on the same images,
    with paired bootstrap intervals: a markdown table (one row per model of ``models``, keys of
    :data:`TABLE_MODELS`, but the baseline; one column per split) and its JSON."""
    from .eval.compare import compare_evaluations

    baseline = out / "eval" / f"baseline{suffix}"
    lines = ["| Model | " + " | ".join(labels) + " |", "|---|" + ":---:|" * len(labels)]
    as_json = {}
    for key in [k for k in models if k != "baseline"]:
        name = names[key.removeprefix("nemo-")]
        rows = compare_evaluations(out / "eval" / f"{key}{suffix}", baseline, splits)
        as_json[name] = {r.split: r.to_json() for r in rows}
        lines.append(f"| {name} | " + " | ".join(r.summary() for r in rows) + " |")
    return "\n".join(lines) + "\n", as_json


@dataclass(frozen=True)
class _DemoRun:
    """What every stage of one :func:`run_demo` call shares."""

    out: Path
    data: Path
    """The synthetic benchmark (``<out>/data``)."""
    settings: DemoSettings
    stages: _Stages
    names: dict[str, str]
    """Model labels (:func:`_model_names`)."""
    pose: PoseConfig
    """The solver's settings."""
    device: str
    deterministic: bool
    paper_rows: bool = False
    """Also StarMap and NeMo with the CAD meshes (``run_demo(paper_rows=True)``)."""

    @property
    def categories(self) -> list[str]:
        return list(self.settings.categories)

    def mesh_types(self) -> tuple[str, ...]:
        """The meshes NeMo is trained with: the cuboids, and the CAD meshes with ``paper_rows``."""
        return MESH_TYPES if self.paper_rows else CUBOID_MESH_TYPES

    def table_models(self) -> tuple[str, ...]:
        """The evaluation folders of the tables (keys of :data:`TABLE_MODELS`), in the paper's order."""
        return TABLE_MODELS if self.paper_rows else tuple(k for k in TABLE_MODELS if k not in ("starmap", "nemo-cad"))

    def train_splits(self) -> list[tuple[str, str]]:
        """``(training split, run-folder suffix)`` of every training round."""
        return [("train", "")] + ([("train_seen", "-seen")] if self.settings.viewpoint_experiment else [])

    def eval_jobs(self) -> list[tuple[str, tuple[str, ...]]]:
        """``(run-folder suffix, test splits)`` of every evaluation round."""
        return [("", TEST_SPLITS)] + ([("-seen", VIEW_SPLITS)] if self.settings.viewpoint_experiment else [])


def run_demo(
    out,
    settings: DemoSettings,
    *,
    ablations: bool = False,
    paper_rows: bool = False,
    device: str = "auto",
    deterministic: bool = False,
    note: str = "",
    echo: Callable[[str], None] = click.echo,
) -> Path:
    """Run (or resume) the demo into ``out``; returns the path of ``results.md``.
    ``paper_rows`` adds the paper's StarMap and NeMo (CAD meshes) rows to Tables 1 and 3 (about
    60 % more time: docs/results.md); ``note`` (e.g. :data:`PRESET_NOTES`) is written under the
    results' heading."""
    from .engine.distributed import resolve_device

    resolve_device(device)  # an unusable --device fails now, not after the benchmark is made
    out = Path(out)
    with FolderLock.acquire(out, what="nemopose demo"):  # one demo per folder (each stage locks its own too)
        return _run_demo(out, settings, ablations, paper_rows, device, deterministic, note, echo)


def _run_demo(out: Path, settings: DemoSettings, ablations, paper_rows, device, deterministic, note: str, echo):
    """:func:`run_demo` once its folder is locked."""
    from .data.synthetic.generate import GENERATOR_VERSION
    from .pose import PoseConfig

    run = _DemoRun(
        out=out,
        data=out / "data",
        settings=settings,
        # the fingerprint leaves out --ablations and --paper-rows: they only add stages, and change none; it holds the
        # benchmark generator's version, so that a folder made by another one is not reused (synth then says so)
        stages=_Stages(out, dict(settings.to_json(), generator_version=GENERATOR_VERSION), echo),
        names=_model_names(settings.backbone),
        pose=PoseConfig(init_samples=settings.init_samples, steps=settings.pose_steps),
        device=device,
        deterministic=deterministic,
        paper_rows=paper_rows,
    )
    # a benchmark made before keypoints were added lacks keypoints.json: synth then remakes it (the same images)
    keypoints = [run.data / c / "keypoints.json" for c in run.categories]
    run.stages.run(
        "synthetic benchmark", lambda: _make_benchmark(run), outputs=[run.data / "manifest.json", *keypoints]
    )
    _train(run)
    _evaluate(run)
    if ablations:
        _evaluate_ablations(run)
    _draw_figures(run)
    return _write_results(run, ablations, note, echo)


def _make_benchmark(run: _DemoRun):
    from .data.synthetic.generate import SynthConfig, SynthCountsMismatch, generate_synthetic

    settings = run.settings
    config = SynthConfig(
        categories=settings.categories,
        n_train=settings.n_train,
        n_test=settings.n_test,
        seed=settings.seed,
        image_scale=settings.image_scale,
        cuboid_vertices=settings.cuboid_vertices,
        photos=settings.photos,
    ).resolved()
    try:
        return generate_synthetic(run.data, config, workers=2)
    except SynthCountsMismatch:  # its message names synth's options, which the demo does not have
        raise SynthCountsMismatch(
            f"{run.data} holds a larger benchmark, made by another preset; give the demo another --out"
        ) from None


def _train(run: _DemoRun) -> None:
    """Train stages: per training split, NeMo with each mesh type per category, then the
    category-specific classifiers and StarMap."""
    from .baseline.train import train_baselines
    from .engine.trainer import train

    out, settings, names = run.out, run.settings, run.names
    for split, suffix in run.train_splits():
        for category in run.categories:
            for mesh in run.mesh_types():
                run_dir = out / "runs" / category / f"nemo-{mesh}{suffix}"
                init_from = ""
                if mesh != "multi_cuboid" and settings.single_from_multi:
                    init_from = str(out / "runs" / category / f"nemo-multi_cuboid{suffix}")
                config = _nemo_config(
                    settings, run.data, category, mesh, split, run.device, init_from, run.deterministic
                )
                run.stages.run(
                    f"train {names[mesh]} {category} ({split})",
                    lambda c=config, r=run_dir: train(c, r, resume=True),
                    outputs=[run_dir / "checkpoints"],
                )
        baselines = [("baseline", "specific", _baseline_overrides)]
        if run.paper_rows:
            baselines.append(("starmap", "starmap", _starmap_overrides))
        for key, mode, overrides in baselines:
            run.stages.run(
                f"train {names[key]} ({split})",
                lambda s=split, x=suffix, k=key, m=mode, o=overrides: train_baselines(
                    out / "runs" / f"{k}{x}",
                    str(run.data),
                    m,
                    run.categories,
                    resume=True,
                    overrides=o(settings, s, run.device, run.deterministic),
                ),
                outputs=[out / "runs" / f"{key}{suffix}"],
            )


def _evaluate(run: _DemoRun) -> None:
    """Evaluation stages: per round, each NeMo model per category, then the baselines."""
    from .baseline.evaluate import evaluate_baseline
    from .eval import evaluate

    out, data, names = run.out, run.data, run.names
    for suffix, splits in run.eval_jobs():
        for mesh in run.mesh_types():
            eval_dir = out / "eval" / f"nemo-{mesh}{suffix}"
            for category in run.categories:
                run.stages.run(
                    f"evaluate {names[mesh]}{suffix} {category}",
                    lambda d=eval_dir, c=category, m=mesh, sp=splits, x=suffix: evaluate(
                        out / "runs" / c / f"nemo-{m}{x}",
                        data,
                        d,
                        splits=sp,
                        pose_config=run.pose,
                        device=run.device,
                        model_name=names[m],
                        rank=0,
                        world_size=1,
                    ),
                    outputs=[eval_dir / "metrics.json", eval_dir / "predictions" / category],
                )
        for key in ("baseline", "starmap") if run.paper_rows else ("baseline",):
            run.stages.run(
                f"evaluate {names[key]}{suffix}",
                lambda k=key, x=suffix, sp=splits: evaluate_baseline(
                    out / "runs" / f"{k}{x}",
                    data,
                    out / "eval" / f"{k}{x}",
                    splits=sp,
                    device=run.device,
                    model_name=names[k],
                ),
                outputs=[out / "eval" / f"{key}{suffix}" / "metrics.json"],
            )


def _evaluate_ablations(run: _DemoRun) -> None:
    """``--ablations``: NeMo-MultiCuboid without the clutter model, without the subtype,
    and with fewer initial poses (Tables 4 and 5)."""
    from .eval import evaluate

    out, data, pose, device = run.out, run.data, run.pose, run.device
    for mesh in ("multi_cuboid",):
        for category in run.categories:
            run_dir = out / "runs" / category / f"nemo-{mesh}"
            run.stages.run(
                f"ablation w/o outlier {category}",
                lambda r=run_dir: evaluate(
                    r,
                    data,
                    out / "eval" / "ablation-no-outlier",
                    splits=TEST_SPLITS,
                    pose_config=replace(pose, clutter=False),
                    device=device,
                    model_name="NeMo w/o outlier",
                    rank=0,
                    world_size=1,
                ),
                outputs=[out / "eval" / "ablation-no-outlier" / "metrics.json"],
            )
            run.stages.run(
                f"ablation w/o subtype {category}",
                lambda r=run_dir: evaluate(
                    r,
                    data,
                    out / "eval" / "ablation-no-subtype",
                    splits=TEST_SPLITS,
                    pose_config=pose,
                    subtype="all",
                    device=device,
                    model_name=run.names[mesh],
                    rank=0,
                    world_size=1,
                ),
                outputs=[out / "eval" / "ablation-no-subtype" / "metrics.json"],
            )
            for n in INIT_ABLATION:
                run.stages.run(
                    f"ablation {n} initial poses {category}",
                    lambda r=run_dir, k=n: evaluate(
                        r,
                        data,
                        out / "eval" / f"ablation-init-{k}",
                        splits=("test",),
                        pose_config=replace(pose, init_samples=k),
                        device=device,
                        model_name=f"{k} initial poses",
                        rank=0,
                        world_size=1,
                    ),
                    outputs=[out / "eval" / f"ablation-init-{n}" / "metrics.json"],
                )


def _draw_figures(run: _DemoRun) -> None:
    from .eval import visualize

    out = run.out
    run.stages.run(
        "figures",
        lambda: visualize(
            out / "runs" / run.categories[0] / "nemo-multi_cuboid",
            run.data,
            "test_L2",
            out / "figures",
            count=run.settings.figures,
            pose_config=run.pose,
            device=run.device,
        ),
        outputs=[out / "figures"],
    )


def _write_results(run: _DemoRun, ablations: bool, note: str, echo: Callable[[str], None]) -> Path:
    """``results.json`` and ``results.md`` (Tables 1 and 3, the gaps to the baseline, with
    ``ablations`` Tables 4 and 5, the figures); the text is echoed too."""
    from .data.format import atomic_write_text

    out, settings = run.out, run.settings
    results: dict = {"settings": settings.to_json(), "ablations": ablations, "paper_rows": run.paper_rows}
    table1 = _read_models(out, run.table_models())
    results["table1"] = table1
    parts = [
        "# nemopose demo results\n",
        _benchmark_description(settings, run.paper_rows),
        *([f"**Note:** {note}\n"] if note else []),
        "## Table 1: pose estimation under occlusion (L0 = no occluder)\n",
        _metrics_table(table1, ("L0", "L1", "L2", "L3")),
        *_occluder_table(table1),
    ]
    if settings.viewpoint_experiment:
        table3 = _read_models(out, [f"{key}-seen" for key in run.table_models()])
        results["table3"] = table3
        parts += [
            "\n## Table 3: trained on seen poses (front and rear), tested on seen and unseen\n",
            _metrics_table(table3, VIEW_SPLITS),
        ]
    parts += _gap_sections(run, results)
    if ablations:
        parts += _ablation_tables(run, results)
    figures = sorted((out / "figures").glob("*.png"))
    panels = [p for p in figures if not p.stem.endswith(("_input", "_mesh", "_occluder", "_landscape"))]
    if panels:
        parts.append("\n## Figures\n")
        parts += [f"![{p.stem}](figures/{p.name})" for p in panels]
    text = "\n".join(parts) + "\n"
    atomic_write_text(out / "results.json", json.dumps(results, indent=2, sort_keys=True) + "\n")
    atomic_write_text(out / "results.md", text)
    echo("\n" + text)
    echo(f"wrote {out / 'results.md'}")
    return out / "results.md"


def _read_models(out: Path, keys) -> dict:
    """The models of the evaluation folders ``<out>/eval/<key>``, merged (name -> entry)."""
    models = {}
    for key in keys:
        models.update(_read_metrics(out / "eval" / key))
    return models


def _benchmark_description(settings: DemoSettings, paper_rows: bool) -> str:
    """The paragraph under the results' heading: benchmark, training and units."""
    return (
        f"Synthetic benchmark: categories {', '.join(settings.categories)}; {settings.n_train} training and "
        f"{settings.n_test} test images per category (each test image also at occlusion levels L1-L3); image scale "
        f"{settings.image_scale} of PASCAL3D+; backbone {settings.backbone} trained from scratch"
        + (
            f" ({'NeMo-SingleCuboid and NeMo, with the CAD meshes' if paper_rows else 'NeMo-SingleCuboid'}: "
            f"fine-tuned for {settings.single_epochs} epoch(s) from the MultiCuboid backbone)"
            if settings.single_from_multi
            else ""
        )
        + (
            "; StarMap (a ResNet with an upsampling head in place of the paper's stacked hourglass) trained as long "
            "as the classifier"
            if paper_rows
            else ""
        )
        + f"; master seed {settings.seed} (benchmark draw and training runs)"
        + (
            f"; occlusion augmentation (patches of other training images) on {settings.occluder_patches:.0%} of the "
            "training images of every model"
            if settings.occluder_patches
            else ""
        )
        + ". Class means weighted by image count; accuracies in percent, MedErr in degrees.\n"
    )


def _gap_sections(run: _DemoRun, results: dict) -> list[str]:
    """ "How sure these gaps are": each NeMo model's Acc pi/6 minus the baseline's per table
    (also stored in ``results['differences']``)."""
    settings, names = run.settings, run.names
    view_experiment = settings.viewpoint_experiment
    gap_tables = [("Table 1", "", TEST_SPLITS, ("L0", "L1", "L2", "L3"))]
    if view_experiment:
        gap_tables.append(("Table 3", "-seen", VIEW_SPLITS, ("seen", "unseen")))
    parts = [
        "\n## How sure these gaps are\n",
        f"Acc pi/6 of each NeMo model{' and of StarMap' if run.paper_rows else ''} minus {names['baseline']}'s, "
        "in points, on the same test images "
        f"({settings.n_test} per occlusion level{'; seen and unseen split the L0 images' if view_experiment else ''}), "
        "with the 95 % interval of a paired bootstrap over images (`nemopose compare`). Where the interval "
        "includes 0, the gap may be chance.\n",
    ]
    results["differences"] = {}
    for title, suffix, splits, labels in gap_tables:
        table, results["differences"][title] = _differences(run.out, names, run.table_models(), suffix, splits, labels)
        parts += [f"\n{title}:\n", table]
    return parts


#: Table 4's row that the demo cannot show, and why (also ``results.json``'s ``table4_not_shown``).
NO_CONTRASTIVE_NOTE = (
    "NeMo w/o contrastive (the paper: Acc pi/6 69.7 / 58.0 / 44.6 / 26.9 at L0-L3) is not shown: its features are "
    "an ImageNet-pretrained ResNet50's, never trained (only the banks are accumulated; random weights would show "
    "nothing), and the demo "
    "uses no ImageNet weights: its models start from random ones, and the weights cannot be downloaded on the "
    "machines nemopose is built on. With them in the torch hub cache, `nemopose train --preset no-contrastive` trains "
    "it (docs/real-datasets.md)."
)


def _ablation_tables(run: _DemoRun, results: dict) -> list[str]:
    """Tables 4 (without the clutter model, without the subtype; a note on the row without
    contrastive training) and 5 (initial poses); stored in ``results`` too."""
    out, names = run.out, run.names
    table4 = _read_models(out, ("nemo-multi_cuboid", "ablation-no-outlier"))
    table4 = {k: v for k, v in table4.items() if k in (names["multi_cuboid"], "NeMo w/o outlier")}
    subtype = _read_metrics(out / "eval" / "ablation-no-subtype")
    table5 = _read_models(out, [f"ablation-init-{n}" for n in INIT_ABLATION])
    results.update(table4=table4, table5=table5, without_subtype=subtype)
    results["table4_not_shown"] = {"NeMo w/o contrastive": NO_CONTRASTIVE_NOTE}
    return [
        "\n## Table 4: ablation (NeMo-MultiCuboid)\n",
        _metrics_table({**table4, **subtype}, ("L0", "L1", "L2", "L3")),
        f"\n{NO_CONTRASTIVE_NOTE}\n",
        "\n## Table 5: number of initial poses (NeMo-MultiCuboid, L0)\n",
        _metrics_table(table5, ("L0",)),
    ]

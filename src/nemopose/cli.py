"""The ``nemopose`` command line. Thin: each command parses options and calls the library.

Heavy imports happen inside the commands so that ``nemopose --help`` stays fast.
"""

from __future__ import annotations

import os
import sys
import traceback
from pathlib import Path

import click

from . import __version__

# light modules (no torch), so that --help stays fast
from .baseline.config import cli_overrides as _baseline_overrides
from .baseline.config import click_options as _baseline_config_options
from .engine.config import DEFAULT_PRESET
from .engine.config import PRESETS as _TRAIN_PRESETS
from .engine.config import click_options as _train_config_options
from .prepare_options import MAX_CUBOID_VERTICES as _MAX_CUBOID_VERTICES  # light modules (no torch)
from .prepare_options import PrepareOptions
from .settings import DEVICES, click_options, given_options
from .settings import FiniteFloatRange as _FiniteFloatRange


def _user_errors() -> tuple[type[Exception], ...]:
    """The library's errors about bad input or settings. Each names its file and field,
    so the commands report it as one ``Error:`` line, never as a traceback."""
    from .baseline.model import BaselineInputError
    from .data.format import FileFieldError
    from .engine.checkpoint import CheckpointError
    from .engine.config import ConfigError
    from .engine.trainer import NonFiniteLossError
    from .eval.store import EvalError
    from .model import BankInputError, PretrainedWeightsUnavailable
    from .pose import SolverInputError

    return (
        ConfigError,
        FileFieldError,
        CheckpointError,
        PretrainedWeightsUnavailable,
        NonFiniteLossError,
        EvalError,
        SolverInputError,
        BankInputError,
        BaselineInputError,
    )


# -- options shared by several commands: each defined once, its help given where it differs --

_TEST_SPLITS = "test,test_L1,test_L2,test_L3"
_SPLIT_NAMES_NOTE = (
    "(the occlusion levels L0-L3 of the tables are the splits test, test_L1, test_L2, test_L3; give split names)"
)


def _checkpoint_option(help: str = "A checkpoint file, or a training run folder (its latest checkpoint)."):
    """``--checkpoint`` (required, an existing file or folder)."""
    return click.option("--checkpoint", required=True, type=click.Path(exists=True, path_type=str), help=help)


def _data_option(param: str = "data_root"):
    """``--data``: a prepared dataset folder (required, existing)."""
    return click.option(
        "--data",
        param,
        required=True,
        type=click.Path(exists=True, file_okay=False, path_type=str),
        help="Prepared dataset folder (holding manifest.json).",
    )


def _device_option(help: str = "auto: CUDA when available."):
    """``--device auto|cpu|cuda`` (default auto)."""
    return click.option("--device", type=click.Choice(list(DEVICES)), default="auto", show_default=True, help=help)


def _progress_option(help: str = "Show a progress bar."):
    """``--progress/--no-progress`` (default: shown)."""
    return click.option("--progress/--no-progress", default=True, show_default=True, help=help)


def _out_option(help: str, param: str = "out_dir", *, file: bool = False, required: bool = True, **attrs):
    """``--out``: an output folder (``file``: an output file) that need not exist yet."""
    kind = click.Path(dir_okay=False, path_type=str) if file else click.Path(file_okay=False, path_type=str)
    return click.option("--out", param, required=required, type=kind, help=help, **attrs)


def _extractor_option():
    """``--extractor MODULE:FUNCTION``: trust the feature extractor of your own a checkpoint names."""
    return click.option(
        "--extractor",
        "trust_extractor",
        default=None,
        metavar="MODULE:FUNCTION",
        help="Load a checkpoint of a feature extractor of your own: the 'package.module:function' it names, given "
        "again, since loading imports that module and runs its code (a checkpoint naming one is refused without).",
    )


def _batch_size_option(default: int, help: str):
    """``--batch-size N`` (N >= 1)."""
    return click.option("--batch-size", type=click.IntRange(min=1), default=default, show_default=True, help=help)


def _num_workers_option():
    """``--num-workers N``: image loading processes of an evaluation (N >= 0)."""
    return click.option(
        "--num-workers", type=click.IntRange(min=0), default=2, show_default=True, help="Image loading processes."
    )


def _splits_option(help: str, default: str | None = _TEST_SPLITS):
    """``--splits SPLIT[,SPLIT...]`` (parsed by :func:`_split_names`)."""
    return click.option(
        "--splits", default=default, show_default=default is not None, metavar="SPLIT[,SPLIT...]", help=help
    )


def _categories_option(help: str, flag: str = "--categories"):
    """``--categories NAME[,NAME...]`` (or ``--category``), repeatable (parsed by :func:`_names`)."""
    return click.option(flag, "categories", multiple=True, metavar="NAME[,NAME...]", help=help)


def _log_info_to_stderr() -> None:
    """Show the library's INFO messages (resumes, skipped work) on stderr."""
    import logging

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")


def _traceback_wanted() -> bool:
    return os.environ.get("NEMOPOSE_TRACEBACK", "") not in ("", "0")


class _Commands(click.Group):
    """The command group; Ctrl-C ends a command with a word on resuming, not just
    "Aborted!"; a rank that stops because rank 0 failed exits with 1 and one line, since
    rank 0 prints the error itself; an OSError (a folder that cannot be written, a full
    disk) is one line naming the path. With ``NEMOPOSE_TRACEBACK=1`` in the environment an
    error line is preceded by the Python traceback behind it (for bug reports)."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except click.ClickException as err:
            # the commands raise their one-line errors "from None": the library's error is the context
            if _traceback_wanted() and err.__context__ is not None:
                traceback.print_exception(err.__context__)
            raise
        except OSError as err:  # an output folder that cannot be written, a full disk: the path and why
            if _traceback_wanted():
                traceback.print_exc()
            where = f": {err.filename}" if err.filename else ""
            raise click.ClickException(f"{err.strerror or err}{where}") from None
        except Exception as err:
            # PeerFailed lives with torch; a command that never loaded it cannot raise it
            # (and --help must not import torch)
            distributed = sys.modules.get("nemopose.engine.distributed")
            if distributed is None or not isinstance(err, distributed.PeerFailed):
                raise
            click.echo(f"stopped: {err}", err=True)
            ctx.exit(1)
        except KeyboardInterrupt:
            click.echo(
                "\nInterrupted. Finished work is kept: run the same command again to continue it "
                "(to continue a training, add --resume).",
                err=True,
            )
            ctx.exit(130)


@click.group(cls=_Commands, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="nemopose")
def main():
    """nemopose: robust category-level 3D pose estimation with Neural Mesh Models (NeMo).

    Errors are one line naming the file and field; set NEMOPOSE_TRACEBACK=1 to have the
    Python traceback behind one printed too (for a bug report).
    """


@main.command()
@click.option(
    "--cad",
    "cad_dir",
    required=True,
    type=click.Path(exists=True, file_okay=False, path_type=str),
    help="CAD folder of one class (PASCAL3D+: CAD/<cls>/) holding 01.off, 02.off, ... (or .obj files), one per "
    "subtype.",
)
@_out_option("Output folder for the cuboid meshes (created when missing).")
@click.option(
    "--mode",
    type=click.Choice(["single", "multi"]),
    default="multi",
    show_default=True,
    help="single: one cuboid over all subtypes (01.off); multi: one cuboid per subtype (NN.off).",
)
@click.option(
    "--vertices",
    "target_vertices",
    type=click.IntRange(min=1, max=_MAX_CUBOID_VERTICES),
    default=1000,
    show_default=True,
    help="Target vertex count N; the grid spacing is sqrt(box surface / N).",
)
@click.option(
    "--coverage",
    type=_FiniteFloatRange(0.0, 1.0, min_open=True),
    default=0.99,
    show_default=True,
    help="Per axis, the box is the narrowest interval holding this fraction of the CAD vertices.",
)
@click.option(
    "--rule",
    type=click.Choice(["nemopose", "release"]),
    default="nemopose",
    show_default=True,
    help="nemopose: this project's grid; release: the published release's files vertex for vertex (its CAD_single / "
    "CAD_multi meshes, which its trained feature banks need; docs/release-models.md).",
)
def cuboid(cad_dir, out_dir, mode, target_vertices, coverage, rule):
    """Build NeMo cuboid meshes from a class's CAD models."""
    from .mesh import make_cuboids, read_off

    try:
        paths = make_cuboids(cad_dir, out_dir, mode=mode, target_vertices=target_vertices, coverage=coverage, rule=rule)
    except ValueError as err:  # bad CAD files: report the file and line, not a traceback
        raise click.ClickException(str(err)) from None
    for path in paths:
        mesh = read_off(path)
        click.echo(f"wrote {path} ({mesh.num_vertices} vertices, {mesh.num_faces} faces)")


@main.group("import")
def import_group():
    """Trained models from elsewhere, as nemopose runs."""


@import_group.command("release")
@click.argument("checkpoint", type=click.Path(exists=True, dir_okay=False, path_type=str), metavar="CKPT.pth")
@click.option("--category", required=True, help="The model's PASCAL3D+ class (saved_model_<category>_799.pth).")
@click.option(
    "--mesh",
    "mesh_type",
    required=True,
    type=click.Choice(["single_cuboid", "multi_cuboid"]),
    help="single_cuboid: a NeMo_Single_799.zip model; multi_cuboid: a NeMo_Multi_799.zip model.",
)
@click.option(
    "--meshes",
    "meshes_dir",
    type=click.Path(exists=True, file_okay=False, path_type=str),
    default=None,
    help="The release's cuboid folder of the class: PASCAL3D+_release1.1/CAD_single/<category> or "
    "CAD_multi/<category>.",
)
@click.option(
    "--cad",
    "cad_dir",
    type=click.Path(exists=True, file_okay=False, path_type=str),
    default=None,
    help="Instead of --meshes: the class's CAD folder (CAD/<category>), from which the release's cuboids are made "
    "by its rule (as nemopose cuboid --rule release does) into OUT/meshes.",
)
@_out_option("The run folder to write: config.json, checkpoints/, provenance.json.")
def import_release_command(checkpoint, category, mesh_type, meshes_dir, cad_dir, out_dir):
    """A checkpoint of the published release (NeMo_Single_799.zip / NeMo_Multi_799.zip) as
    a nemopose run that evaluate, infer and visualize read like any other."""
    from .engine.release import import_release

    if (meshes_dir is None) == (cad_dir is None):
        raise click.UsageError(
            "give the release's cuboid meshes (--meshes) or the class's CAD models (--cad), one of them"
        )
    try:
        written = import_release(
            checkpoint, out_dir, category=category, mesh_type=mesh_type, meshes_dir=meshes_dir, cad_dir=cad_dir
        )
    except _user_errors() as err:
        raise click.ClickException(str(err)) from None
    click.echo(f"wrote {written}")
    click.echo(f"next: nemopose evaluate --checkpoint {out_dir} --data DATA --out EVAL")


@main.command()
@_out_option("Output folder of the prepared dataset (new or empty, or an earlier run to resume).")
@_categories_option("Categories to make (repeat or comma-separate; default: all of car, aeroplane, chair, bottle).")
@click.option(
    "--n-train", type=click.IntRange(min=0), default=200, show_default=True, help="Training images per category."
)
@click.option(
    "--n-test",
    type=click.IntRange(min=0),
    default=100,
    show_default=True,
    help="Test images per category (each also gets occluded copies L1, L2, L3).",
)
@click.option(
    "--seed", type=int, default=0, show_default=True, help="Master seed; the same seed gives the same images."
)
@click.option(
    "--workers",
    type=click.IntRange(min=1),
    default=2,
    show_default=True,
    help="Rendering processes (1: no subprocesses).",
)
@_progress_option()
@click.option(
    "--preview",
    type=click.Path(dir_okay=False, path_type=str),
    default=None,
    help="Also save a contact sheet (one test image per category at L0-L3) to this .jpg/.png file.",
)
@click.option(
    "--image-scale",
    type=_FiniteFloatRange(0.05, 4.0),
    default=1.0,
    show_default=True,
    help="Resolution relative to PASCAL3D+ (viewport 3000 x scale; class crops scaled, multiples of 32).",
)
@click.option(
    "--photos",
    default="",
    metavar="bundled|FOLDER",
    help="Crop backgrounds and occluder fills from photographs: 'bundled' (scikit-image's sample photos) or a "
    "folder (train/ and test/ sub-folders, or alternate files). Default: procedural textures.",
)
def synth(out_dir, categories, n_train, n_test, seed, workers, progress, preview, image_scale, photos):
    """Make the embedded synthetic benchmark (a PASCAL3D+ stand-in with occlusion levels L0-L3)."""
    from .data.synthetic.generate import SynthConfig, generate_synthetic

    names = tuple(n.strip() for item in categories for n in item.split(",") if n.strip())
    try:
        config = SynthConfig(
            categories=names, n_train=n_train, n_test=n_test, seed=seed, image_scale=image_scale, photos=photos
        ).resolved()
        manifest = generate_synthetic(out_dir, config, workers=workers, progress=progress)
    except ValueError as err:  # unknown category, a folder holding something else
        raise click.ClickException(str(err)) from None
    for name, info in sorted(manifest.categories.items()):
        counts = ", ".join(f"{split} {n}" for split, n in sorted(info.splits.items()))
        click.echo(f"{name}: {counts}")
    click.echo(f"wrote {out_dir}")
    if preview:
        from .data.synthetic.preview import preview_sheet

        try:
            click.echo(f"wrote {preview_sheet(out_dir, preview)}")
        except ValueError as err:  # e.g. --n-test 0: nothing to show
            raise click.ClickException(str(err)) from None


# -- nemopose train (engine helper) ---------------------------------------------------------


@main.command("train")
@_out_option("Run folder: config.json, metrics.jsonl and checkpoints/ go here.", "run_dir")
@click.option(
    "--preset",
    type=click.Choice(sorted(_TRAIN_PRESETS)),
    default=None,
    help=f"Named settings to start from (default: {DEFAULT_PRESET}; with --resume: the run's saved config.json).",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    default=None,
    help="A saved config.json to start from instead of a preset; flags still override it.",
)
@click.option(
    "--resume",
    is_flag=True,
    default=False,
    help="Continue exactly from the latest checkpoint in --out, with its saved config.json; where --out holds no "
    "checkpoint yet, start from step 0 (a folder without config.json then needs --data and --category).",
)
@_train_config_options
def train_command(run_dir, preset, config_file, resume, **options):
    """Train a NeMo model (backbone + neural mesh feature banks) on one category.

    Several GPUs or nodes: torchrun --nproc_per_node N -m nemopose train ...
    """
    from .engine.config import SettingsConflict, cli_overrides, resolve_config
    from .engine.trainer import train

    _log_info_to_stderr()
    try:
        config = resolve_config(
            run_dir, preset=preset, config_file=config_file, resume=resume, overrides=cli_overrides(options)
        )
        result = train(config, run_dir, resume=resume)
    except SettingsConflict as err:  # options that disagree: a usage error (exit status 2)
        raise click.UsageError(str(err)) from None
    except _user_errors() as err:
        raise click.ClickException(str(err)) from None
    if result.is_main:
        click.echo(f"finished at step {result.step}; latest checkpoint: {result.checkpoint}")


# -- nemopose evaluate / infer / visualize (pose helper) --------------------------------------


def _pose_options(translation_default: bool):
    """The render-and-compare settings shared by evaluate, infer and visualize: an option
    per :class:`~nemopose.pose.PoseConfig` field the command line sets, generated from the
    fields (:func:`nemopose.settings.click_options`; keywords ``pose_<field>``, which
    :func:`_pose_config` reads), and ``--device``. ``translation_default``: the command's
    default of ``--translation`` (infer's objects need not be centred)."""
    from .pose.config import PoseConfig  # no torch

    def decorate(func):
        func = _device_option("Where features and poses are computed (auto: CUDA when available).")(func)
        return click_options(PoseConfig, PoseConfig(translation=translation_default), prefix="pose_")(func)

    return decorate


def _pose_config(options: dict, translation_default: bool = False):
    """The :class:`~nemopose.pose.PoseConfig` of a command's :func:`_pose_options` values
    (the options not given keep the config's defaults, ``translation`` the command's)."""
    from .pose import PoseConfig

    return PoseConfig(**{"translation": translation_default, **given_options(PoseConfig, options, prefix="pose_")})


@main.command("evaluate")
@_checkpoint_option()
@_data_option()
@_splits_option(f"Splits of the model's category to evaluate {_SPLIT_NAMES_NOTE}.")
@_out_option("Output folder: predictions/*.jsonl, metrics.json, table.md (a rerun resumes).")
@click.option(
    "--subtype",
    type=click.Choice(["given", "all", "both"]),
    default="given",
    show_default=True,
    help="given: the ground-truth subtype's mesh (paper); all: every subtype, lowest loss wins ('w/o subtype'); both.",
)
@_batch_size_option(32, "Images per feature-extraction batch.")
@_num_workers_option()
@click.option(
    "--name",
    "model_name",
    default=None,
    help="Model name in the tables (default: from the mesh type, e.g. NeMo-MultiCuboid).",
)
@_progress_option()
@_extractor_option()
@_pose_options(translation_default=False)
def evaluate_command(
    checkpoint,
    data_root,
    splits,
    out_dir,
    subtype,
    batch_size,
    num_workers,
    model_name,
    progress,
    trust_extractor,
    **pose,
):
    """Estimate poses on test splits; write predictions, metrics and the paper's Table 1.

    Several processes: torchrun --nproc_per_node N -m nemopose evaluate ... (images are
    sharded over the processes, rank 0 merges).
    """
    from .eval.evaluation import evaluate

    names = _split_names(splits)
    device = pose.pop("device")
    try:
        summary = evaluate(
            checkpoint,
            data_root,
            out_dir,
            splits=names,
            pose_config=_pose_config(pose),
            subtype=subtype,
            batch_size=batch_size,
            num_workers=num_workers,
            device=device,
            model_name=model_name,
            progress=progress,
            trust_extractor=trust_extractor or False,
        )
    except _user_errors() as err:
        raise click.ClickException(str(err)) from None
    if summary.rank != 0:
        return
    for key in sorted(summary.solved):
        click.echo(f"{summary.category} {key}: solved {summary.solved[key]}, already done {summary.skipped[key]}")
    if summary.table_file is not None:
        click.echo(f"wrote {summary.metrics_file} and {summary.table_file}")


# -- nemopose prepare (real datasets) -------------------------------------------------------


def _split_names(splits: str) -> tuple[str, ...]:
    """``--splits test,test_L1`` -> ``("test", "test_L1")``; an empty list is a usage error."""
    names = _folder_names((splits,), "--splits")
    if not names:
        raise click.BadParameter("give at least one split", param_hint="--splits")
    return names


def _folder_names(values, flag: str) -> tuple[str, ...]:
    """:func:`_names` of category or split names, which become folder names: a usage error
    naming ``flag`` for one with a path separator or ``..`` (:func:`~nemopose.settings.name_problem`)."""
    from .settings import name_problem

    names = _names(values)
    for name in names:
        if name_problem(name):
            raise click.BadParameter(name_problem(name), param_hint=flag)
    return names


def _names(values) -> tuple[str, ...]:
    """``--categories a,b --categories c,a`` -> ``("a", "b", "c")`` (first mention order)."""
    return tuple(dict.fromkeys(n.strip() for item in values for n in item.split(",") if n.strip()))


def _crop_size_option(ctx, param, value):
    if value is None:
        return None
    from .data.prepare.common import parse_crop_size

    try:
        size = parse_crop_size(value)
    except ValueError as err:
        raise click.BadParameter(str(err)) from None
    if size[0] % 32 or size[1] % 32:  # found out only at training time otherwise
        click.echo(
            f"warning: --crop-size {size[0]}x{size[1]} is not a multiple of 32: NeMo's backbone (stride 8, "
            "decoder from stride 32) refuses such crops; the classification baselines take them",
            err=True,
        )
    return size


def _prepare_common_options(func):
    """Options shared by every ``nemopose prepare`` command: ``--out`` and one option per
    :class:`~nemopose.prepare_options.PrepareOptions` field (generated)."""
    crop_size = dict(type=str, metavar="HxW", callback=_crop_size_option)
    extra = {"strict": dict(is_flag=True), "crop_size": crop_size}
    func = click_options(PrepareOptions, PrepareOptions(), extra=extra)(func)
    return _out_option("Output folder of the prepared dataset (new or empty, or an earlier run to resume or extend).")(
        func
    )


def _run_prepare(prepare, root: str, categories, out_dir: str, options: dict, **dataset_options) -> None:
    """Run a ``prepare_*`` converter with the command's options (``options``: the
    generated ones, None where not given) and print its summary."""
    from .data.prepare import format_summary

    settings = PrepareOptions(**given_options(PrepareOptions, options))
    try:
        result = prepare(
            root, out_dir, _folder_names(categories, "--categories") or None, options=settings, **dataset_options
        )
    except ValueError as err:  # PrepareError and bad arguments: the file and field, no traceback
        raise click.ClickException(str(err)) from None
    click.echo(format_summary(result.summary))
    skipped = len(result.problems)
    click.echo(f"wrote {result.out} ({skipped} skipped items listed in {result.out / 'prepare_problems.jsonl'})")
    empty = [
        f"{c}/{s}"
        for c, splits in sorted(result.summary.items())
        for s, item in sorted(splits.items())
        if not item.get("kept")
    ]
    if empty:  # e.g. an occlusion level whose list is missing: training or evaluating it would find nothing
        click.echo(
            f"warning: {len(empty)} splits hold no images: {', '.join(empty)} (see the lines above and "
            f"{result.out / 'prepare_problems.jsonl'})",
            err=True,
        )


@main.group("prepare")
def prepare_group():
    """Convert a real dataset (PASCAL3D+, OccludedPASCAL3D+, ObjectNet3D) to the prepared format."""


@prepare_group.command("pascal3d")
@click.option(
    "--root",
    required=True,
    type=click.Path(exists=True, file_okay=False, path_type=str),
    help="The PASCAL3D+_release1.1 folder (Annotations, Images, Image_sets, CAD).",
)
@_categories_option("Classes to prepare (repeat or comma-separate; default: all 12 PASCAL3D+ classes).")
@click.option(
    "--occluded-root",
    type=click.Path(exists=True, file_okay=False, path_type=str),
    default=None,
    help="The OccludedPASCAL3D+ folder (images, annotations, lists): adds test_L1, test_L2, test_L3.",
)
@click.option(
    "--coarse-fallback/--skip-coarse",
    default=True,
    show_default=True,
    help="Objects with distance 0 (coarse viewpoint only): keep them with their coarse viewpoint and the "
    "224/min(box side) scale, as the published preparation does, or skip them (reason coarse_only).",
)
@_prepare_common_options
def prepare_pascal3d_command(root, categories, occluded_root, coarse_fallback, out_dir, **options):
    """PASCAL3D+ ImageNet subset: train from the *_imagenet_train lists, test from *_imagenet_val."""
    from .data.prepare import prepare_pascal3d

    dataset_options = dict(occluded_root=occluded_root, coarse_fallback=coarse_fallback)
    _run_prepare(prepare_pascal3d, root, categories, out_dir, options, **dataset_options)


@prepare_group.command("objectnet3d")
@click.option(
    "--root",
    required=True,
    type=click.Path(exists=True, file_okay=False, path_type=str),
    help="The ObjectNet3D folder (Annotations, Images, Image_sets, CAD/off).",
)
@_categories_option("Classes to prepare (repeat or comma-separate; default: the 18 classes reported for NeMo).")
@click.option(
    "--objects",
    type=click.Choice(["first", "all"]),
    default="first",
    show_default=True,
    help="Per image and class: the first object of the class, or every object of it.",
)
@click.option(
    "--test-list",
    type=click.Choice(["val", "test"]),
    default="val",
    show_default=True,
    help="The Image_sets list used as the test split.",
)
@_prepare_common_options
def prepare_objectnet3d_command(root, categories, objects, test_list, out_dir, **options):
    """ObjectNet3D: train from Image_sets/train.txt, test from val.txt; all objects, occluded and truncated included."""
    from .data.prepare import prepare_objectnet3d

    _run_prepare(prepare_objectnet3d, root, categories, out_dir, options, objects=objects, test_list=test_list)


@main.command("infer")
@_checkpoint_option()
@click.argument(
    "inputs", nargs=-1, required=True, type=click.Path(exists=True, path_type=str), metavar="IMAGE_OR_DIR..."
)
@_out_option("Output folder: poses.jsonl and overlays.")
@click.option(
    "--focal",
    type=_FiniteFloatRange(min=0, min_open=True),
    default=None,
    help="Camera focal (PASCAL3D+ units). [default: the training images', stored in the checkpoint; else 1]",
)
@click.option(
    "--viewport",
    type=_FiniteFloatRange(min=0, min_open=True),
    default=None,
    help="Camera viewport (pixels per focal unit). [default: the training images', stored in the checkpoint; else "
    "3000]",
)
@click.option(
    "--boxes",
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    default=None,
    help='The objects\' boxes: CSV with columns file,x1,y1,x2,y2 (.csv) or JSON lines {"file", "box"} or '
    '{"file", "boxes": [...]} (as `nemopose detect` writes), in image pixels; relative files are taken from this '
    "file's folder, and several boxes for one file are several objects. "
    "Each box is cropped around, scaled to about the training crops' object size; images without a box are fitted "
    "whole.",
)
@click.option(
    "--object-size",
    type=_FiniteFloatRange(min=0, min_open=True),
    default=None,
    help="With --boxes: the size sqrt(box area) a box is scaled to, in crop pixels. [default: the training crops' "
    "median, stored in the checkpoint]",
)
@click.option(
    "--detect",
    is_flag=True,
    default=False,
    help="Find the boxes first, as `nemopose detect` does with its default detector for the model's category; they "
    "go to OUT/detections.jsonl (kept for a rerun) and are used as --boxes.",
)
@click.option(
    "--coco-class",
    "coco_classes",
    default=None,
    metavar="NAME[,NAME...]",
    help="With --detect: the COCO classes to keep. [default: the model's category's]",
)
@_batch_size_option(8, "Images per batch.")
@click.option("--overlays/--no-overlays", default=True, show_default=True, help="Write <stem>_overlay.png per image.")
@_progress_option()
@_extractor_option()
@_pose_options(translation_default=True)
def infer_command(
    checkpoint,
    inputs,
    out_dir,
    focal,
    viewport,
    boxes,
    object_size,
    detect,
    coco_classes,
    batch_size,
    overlays,
    progress,
    trust_extractor,
    **pose,
):
    """Poses of plain images (JPEG, PNG, BMP, TIFF, WebP) of the model's category, with overlays.

    Each image is fitted into the model's crop whole, so the object should fill it about
    as it filled the training crops; or give the objects' boxes (--boxes, e.g. from
    `nemopose detect`), or have them found (--detect), to have each image cropped around
    its objects.

    Writes OUT/poses.jsonl (one line per object: per image, or per box; angles in radians
    and degrees; subtype is the 0-based mesh index, cad_index - 1) and
    OUT/<stem>_overlay.png per image (<stem>_obj<k>_overlay.png per box of an image with
    several; at crop resolution), and for a boxed image OUT/<stem>_poses.png, the whole
    photo with every object's mesh. A file that is not a readable image, or a box that
    misses its image, is skipped with a warning (and tried again by a rerun); the command
    then exits with status 1 after solving the others. A rerun into the same OUT solves
    only the objects that are not in poses.jsonl yet.
    """
    from .eval.inference import infer

    _log_info_to_stderr()
    device = pose.pop("device")
    if object_size is not None and boxes is None and not detect:
        raise click.UsageError("--object-size frames the boxes of --boxes or --detect; give one of them too")
    if detect and boxes is not None:
        raise click.UsageError("--detect finds the boxes that --boxes gives; give one of them")
    if coco_classes and not detect:
        raise click.UsageError("--coco-class chooses what --detect finds; give --detect too")
    try:
        rows = infer(
            checkpoint,
            list(inputs),
            out_dir,
            pose_config=_pose_config(pose, translation_default=True),
            focal=focal,
            viewport=viewport,
            batch_size=batch_size,
            device=device,
            overlays=overlays,
            progress=progress,
            boxes=boxes,
            object_size=object_size,
            detect=detect,
            coco_classes=_names([coco_classes]) if coco_classes else None,
            trust_extractor=trust_extractor or False,
        )
    except _user_errors() as err:
        raise click.ClickException(str(err)) from None
    for row, earlier in zip(rows, rows.earlier):
        name = f"{row['file']} object {row['object']}" if rows.by_object else row["file"]
        click.echo(
            f"{name}: azimuth {row['azimuth_deg']:.1f}, elevation {row['elevation_deg']:.1f}, "
            f"theta {row['theta_deg']:.1f} deg, distance {row['distance']:.2f}, subtype {row['subtype']}"
            + (" (solved by an earlier run)" if earlier else "")
        )
    if rows.objects:
        click.echo(f"wrote {Path(out_dir) / 'poses.jsonl'}")
    else:
        click.echo("no objects to solve: every image has an empty list of boxes")
    if len(rows) < rows.objects:  # the others were named in the warnings
        what = "objects" if rows.by_object else "files"
        raise click.ClickException(
            f"{rows.objects - len(rows)} of the {rows.objects} {what} are not readable images"
            f"{' (or their box misses them)' if rows.boxed else ''} and have no pose (see the warnings above); "
            "the others are done"
        )


@main.command("detect")
@click.argument(
    "inputs", nargs=-1, required=True, type=click.Path(exists=True, path_type=str), metavar="IMAGE_OR_DIR..."
)
@click.option(
    "--category", required=True, help="The model's category (a PASCAL3D+ name such as car, or a COCO class name)."
)
@_out_option("The boxes file to write (JSON lines, for infer --boxes); a rerun continues it.", "out_file", file=True)
@click.option(
    "--coco-class",
    "coco_classes",
    default=None,
    metavar="NAME[,NAME...]",
    help="The COCO classes to keep (e.g. car,truck). [default: the category's: car -> car, aeroplane -> airplane, "
    "sofa -> couch, ...]",
)
@click.option(
    "--detector",
    type=click.Choice(
        sorted(
            ("fasterrcnn_resnet50_fpn_v2", "fasterrcnn_mobilenet_v3_large_fpn", "fasterrcnn_mobilenet_v3_large_320_fpn")
        )
    ),
    default="fasterrcnn_resnet50_fpn_v2",
    show_default=True,
    help="torchvision's COCO detector (the mobilenet ones are faster on a CPU, and less accurate).",
)
@click.option(
    "--min-score",
    type=_FiniteFloatRange(min=0, max=1),
    default=0.5,
    show_default=True,
    help="The least detection score kept.",
)
@click.option(
    "--max-objects",
    type=click.IntRange(min=1),
    default=None,
    help="Keep at most this many boxes per image, the best. [default: all]",
)
@_batch_size_option(4, "Images per batch.")
@_device_option()
@_progress_option()
def detect_command(
    inputs, category, out_file, coco_classes, detector, min_score, max_objects, batch_size, device, progress
):
    """Find the objects of a category in plain images with a COCO-trained detector and
    write their boxes for `nemopose infer --boxes`.

    One JSON line per image: {"file", "boxes", "scores", "labels"}, best first; an image
    without detection has "boxes": [] (infer then gives it no pose). The detector's weights
    come through the torch hub cache (downloaded on first use; on a machine without
    network, put the file that the error names there). A rerun into the same --out
    detects only the images it does not list yet.
    """
    from .eval.detect import detect_boxes

    _log_info_to_stderr()
    classes = _names([coco_classes]) if coco_classes else None
    try:
        boxes = detect_boxes(
            list(inputs),
            out_file,
            category,
            coco_classes=classes,
            detector=detector,
            min_score=min_score,
            max_objects=max_objects,
            batch_size=batch_size,
            device=device,
            progress=progress,
        )
    except _user_errors() as err:
        raise click.ClickException(str(err)) from None
    found = sum(len(b) for b in boxes.values())
    empty = sum(not b for b in boxes.values())
    click.echo(f"wrote {out_file}: {found} boxes in {len(boxes) - empty} images; {empty} images without a {category}")
    click.echo(f"next: nemopose infer --checkpoint RUN {' '.join(inputs)} --boxes {out_file} --out POSES")


@main.command("visualize")
@_checkpoint_option()
@_data_option()
@click.option("--split", default="test", show_default=True, help="Split of the model's category.")
@click.option(
    "--ids", default=None, metavar="ID[,ID...]", help="Record ids to draw (default: the first --count records)."
)
@click.option(
    "--count", type=click.IntRange(min=1), default=4, show_default=True, help="Images to draw when --ids is not given."
)
@_out_option("Output folder for the PNG files.")
@click.option(
    "--subtype",
    type=click.Choice(["given", "all"]),
    default="given",
    show_default=True,
    help="given: the ground-truth subtype's mesh; all: every subtype, lowest loss wins.",
)
@click.option("--landscape/--no-landscape", default=True, show_default=True, help="Draw the loss landscape panel.")
@click.option(
    "--landscape-step",
    type=_FiniteFloatRange(min=0.1),
    default=5.0,
    show_default=True,
    help="Landscape sampling step (degrees; 360 / step losses per angle).",
)
@_progress_option()
@_extractor_option()
@_pose_options(translation_default=False)
def visualize_command(
    checkpoint,
    data_root,
    split,
    ids,
    count,
    out_dir,
    subtype,
    landscape,
    landscape_step,
    progress,
    trust_extractor,
    **pose,
):
    """The paper's figure panels for chosen images: input, mesh at the prediction,
    occluder localisation and the loss landscape around the ground truth."""
    from .eval.visualization import visualize

    _log_info_to_stderr()
    device = pose.pop("device")
    _folder_names((split,), "--split")
    id_list = [i.strip() for i in ids.split(",") if i.strip()] if ids else None
    try:
        paths = visualize(
            checkpoint,
            data_root,
            split,
            out_dir,
            ids=id_list,
            count=count,
            pose_config=_pose_config(pose),
            subtype=subtype,
            landscape=landscape,
            step_deg=landscape_step,
            device=device,
            progress=progress,
            trust_extractor=trust_extractor or False,
        )
    except _user_errors() as err:
        raise click.ClickException(str(err)) from None
    for path in paths:
        if not path.stem.endswith(("_input", "_mesh", "_occluder")):
            click.echo(f"wrote {path}")


# -- nemopose baseline train / evaluate (baseline helper) -------------------------------------


@main.group("baseline")
def baseline_group():
    """The paper's baselines: pose classifiers (Res50-Specific / Res50-General) and StarMap."""


@baseline_group.command("train")
@_data_option("data")
@click.option(
    "--mode",
    required=True,
    type=click.Choice(["specific", "general", "starmap"]),
    help="specific: one classifier per category (OUT/<category>/); general: one classifier for all categories "
    "(OUT/general/); starmap: one StarMap keypoint network for all categories (OUT/starmap/; needs the data's "
    "keypoints).",
)
@_categories_option(
    "Categories to train (repeat or comma-separate; default: every category of the dataset).", "--category"
)
@_out_option("Output folder holding one run folder per network.")
@_baseline_config_options
@click.option(
    "--resume",
    is_flag=True,
    default=False,
    help="Continue every run exactly from its latest checkpoint in --out (finished runs are skipped).",
)
def baseline_train_command(data, mode, categories, out_dir, resume, **options):
    """Train pose classifiers (specific: one per category; general: one for all) or StarMap."""
    from .baseline.train import train_baselines

    _log_info_to_stderr()
    overrides = _baseline_overrides(options)
    try:
        categories = _folder_names(categories, "--category") or None
        results = train_baselines(out_dir, data, mode, categories, resume=resume, overrides=overrides)
    except _user_errors() as err:
        raise click.ClickException(str(err)) from None
    if all(result.is_main for result in results):
        for result in results:
            click.echo(f"{result.run_dir}: finished at step {result.step}; latest checkpoint: {result.checkpoint}")


@baseline_group.command("evaluate")
@_checkpoint_option(
    "A checkpoint file, a run folder (its latest checkpoint), or a 'baseline train --out' folder (all its runs)."
)
@_data_option()
@_splits_option(f"Splits to evaluate for every category {_SPLIT_NAMES_NOTE}.")
@_out_option("Output folder: predictions/, metrics.json, table.md (a rerun resumes).")
@_categories_option("Only these categories (default: every category of the checkpoints).", "--category")
@click.option(
    "--refine",
    type=click.Choice(["none", "soft"]),
    default="none",
    show_default=True,
    help="none: the arg-max bin's centre; soft: soft-argmax over that bin and its neighbours (stays in the bin); "
    "classifiers only.",
)
@_batch_size_option(32, "Images per forward pass.")
@_num_workers_option()
@_device_option()
@click.option(
    "--name",
    "model_name",
    default=None,
    help="Model name in the tables (default: e.g. Res50-Specific, Res18-General (soft), StarMap).",
)
@click.option(
    "--alignment",
    type=click.Choice(["weighted", "ransac"]),
    default=None,
    help="StarMap: the viewpoint from the peaks by the weighted alignment of all or by RANSAC [default: the "
    "training config's].",
)
@_progress_option()
def baseline_evaluate_command(
    checkpoint,
    data_root,
    splits,
    out_dir,
    categories,
    refine,
    batch_size,
    num_workers,
    device,
    model_name,
    alignment,
    progress,
):
    """Predict poses with trained classifiers or StarMap; write predictions, metrics.json and table.md."""
    from .baseline.evaluate import evaluate_baseline

    names = _split_names(splits)
    try:
        summary = evaluate_baseline(
            checkpoint,
            data_root,
            out_dir,
            splits=names,
            categories=_folder_names(categories, "--category") or None,
            refine=refine,
            batch_size=batch_size,
            num_workers=num_workers,
            device=device,
            model_name=model_name,
            progress=progress,
            alignment=alignment,
        )
    except _user_errors() as err:
        raise click.ClickException(str(err)) from None
    for key in sorted(summary.solved):
        click.echo(f"{key}: predicted {summary.solved[key]}, already done {summary.skipped[key]}")
    click.echo(f"wrote {summary.metrics_file} and {summary.table_file}")


@main.command("table")
@click.argument(
    "eval_dirs",
    nargs=-1,
    required=True,
    type=click.Path(exists=True, file_okay=False, path_type=str),
    metavar="EVAL_DIR...",
)
@_out_option("Also write the tables to this Markdown file.", "out_file", file=True, required=False, default=None)
@click.option(
    "--by-category",
    type=click.Choice(["acc_pi_6", "acc_pi_18", "median_error_deg"]),
    default=None,
    help="Add a table per split with a column per category, of this metric (as the paper reports ObjectNet3D).",
)
def table_command(eval_dirs, out_file, by_category):
    """The models of several evaluation folders (`evaluate` and `baseline evaluate`
    --out folders) in one table laid out like the paper's Table 1: a row per model, in
    the order given; columns for the occlusion levels that some model has."""
    from .data.format import atomic_write_text
    from .eval.reports import combined_tables
    from .eval.store import EvalError

    try:
        text = combined_tables(list(eval_dirs), by_category=by_category)
    except EvalError as err:
        raise click.ClickException(str(err)) from None
    click.echo(text, nl=False)
    if out_file:
        Path(out_file).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(Path(out_file), text)
        click.echo(f"wrote {out_file}", err=True)


@main.command("compare")
@click.argument("eval_a", type=click.Path(exists=True, file_okay=False, path_type=str))
@click.argument("eval_b", type=click.Path(exists=True, file_okay=False, path_type=str))
@_splits_option("Splits to compare (default: every split both folders have).", default=None)
@click.option(
    "--threshold-deg",
    type=_FiniteFloatRange(0, 180, min_open=True),
    default=30.0,
    show_default=True,
    help="An image is right when its rotation error is below this (30: Acc pi/6, 10: Acc pi/18).",
)
@click.option(
    "--confidence",
    type=_FiniteFloatRange(0, 1, min_open=True, max_open=True),
    default=0.95,
    show_default=True,
    help="Level of the bootstrap interval of the difference.",
)
@click.option("--name-a", default="A", show_default=True, help="Column name of EVAL_A's accuracy.")
@click.option("--name-b", default="B", show_default=True, help="Column name of EVAL_B's accuracy.")
def compare_command(eval_a, eval_b, splits, threshold_deg, confidence, name_a, name_b):
    """Accuracy of EVAL_A minus EVAL_B on the same test images, with a paired-bootstrap
    confidence interval per split (EVAL_A, EVAL_B: folders of `evaluate` or
    `baseline evaluate`). A folder evaluated with `--subtype both` is compared through
    its `given` (ground-truth subtype) predictions."""
    import math

    from .eval.compare import compare_evaluations, comparison_markdown
    from .eval.store import EvalError

    names = None if splits is None else _split_names(splits)
    try:
        rows = compare_evaluations(eval_a, eval_b, names, threshold=math.radians(threshold_deg), confidence=confidence)
    except EvalError as err:
        raise click.ClickException(str(err)) from None
    click.echo(f"Accuracy (rotation error below {threshold_deg:g} degrees), in percent:\n")
    click.echo(comparison_markdown(rows, name_a, name_b), nl=False)


@main.command("demo")
@_out_option(
    "Output folder (data, runs, evaluations, figures, results.md); a rerun reuses finished stages.",
    required=False,
    default="demo-out",
    show_default=True,
)
@click.option(
    "--quick",
    is_flag=True,
    help="The same pipeline, smaller (under 3 minutes on two CPU cores; too little training for accurate models).",
)
@click.option(
    "--preset",
    type=click.Choice(["default", "long", "quick", "smoke"]),
    default=None,
    help="Sizes by name (--quick = quick; long: twice the training and three times the test images of "
    "default, about 30 minutes on two CPU cores; smoke only proves the pipeline runs).",
)
@click.option(
    "--ablations",
    is_flag=True,
    help="Also the w/o-outlier, w/o-subtype and initial-pose-count ablations (Tables 4, 5).",
)
@click.option(
    "--paper-rows",
    is_flag=True,
    help="Also the paper's StarMap (keypoints) and NeMo (CAD meshes) rows of Tables 1 and 3 (about 80 % more time).",
)
@_device_option("Device for training and pose solving.")
@click.option(
    "--seed",
    type=click.IntRange(min=0),
    default=None,
    help="Master seed of the benchmark draw and of every training run [default: the preset's, 0]; another seed "
    "repeats the whole experiment independently (use another --out).",
)
@click.option(
    "--occluder-patches",
    type=_FiniteFloatRange(0, 1),
    default=None,
    help="Occlusion augmentation for NeMo and the baseline alike: the chance per training image of patches of "
    "another training image pasted over the object [default: the preset's, 0].",
)
@click.option(
    "--photos",
    default=None,
    metavar="bundled|FOLDER",
    help="Benchmark backgrounds and occluder fills cropped from photographs ('bundled': scikit-image's sample "
    "photos; or a folder, as 'nemopose synth --photos') [default: the preset's].",
)
@click.option(
    "--deterministic",
    is_flag=True,
    help="Deterministic CUDA kernels for every training (slower; CPU training is deterministic anyway).",
)
def demo_command(out_dir, quick, preset, ablations, paper_rows, device, seed, occluder_patches, photos, deterministic):
    """The paper's experiments end to end on the embedded synthetic benchmark: data,
    NeMo (MultiCuboid, SingleCuboid) and baseline training, evaluation on L0-L3 and
    seen/unseen poses, tables and figures."""
    from dataclasses import replace

    from .demo import PRESET_NOTES, PRESETS, run_demo

    if quick and preset not in (None, "quick"):
        raise click.UsageError("--quick and --preset disagree")
    preset = preset or ("quick" if quick else "default")
    settings = PRESETS[preset]
    if seed is not None:
        settings = replace(settings, seed=seed)
    if occluder_patches is not None:
        settings = replace(settings, occluder_patches=occluder_patches)
    if photos is not None:
        settings = replace(settings, photos=photos)
    try:
        run_demo(
            out_dir,
            settings,
            ablations=ablations,
            paper_rows=paper_rows,
            device=device,
            deterministic=deterministic,
            note=PRESET_NOTES.get(preset, ""),
        )
    except ValueError as err:  # every nemopose input error is a ValueError naming its source
        raise click.ClickException(str(err)) from None


if __name__ == "__main__":  # python -m nemopose.cli
    main()

"""The ``nemopose`` command line. Thin: each command parses options and calls the library.

Heavy imports happen inside the commands so that ``nemopose --help`` stays fast.
"""

from __future__ import annotations

import click

from . import __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="nemopose")
def main():
    """nemopose: robust category-level 3D pose estimation with Neural Mesh Models (NeMo)."""


@main.command()
@click.option(
    "--cad",
    "cad_dir",
    required=True,
    type=click.Path(exists=True, file_okay=False, path_type=str),
    help="PASCAL3D+ CAD folder of one class (CAD/<cls>/ holding 01.off, 02.off, ...).",
)
@click.option(
    "--out",
    "out_dir",
    required=True,
    type=click.Path(file_okay=False, path_type=str),
    help="Output folder for the cuboid meshes (created when missing).",
)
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
    type=click.IntRange(min=1),
    default=1000,
    show_default=True,
    help="Target vertex count N; the grid spacing is sqrt(box surface / N).",
)
@click.option(
    "--coverage",
    type=click.FloatRange(0.0, 1.0, min_open=True),
    default=0.99,
    show_default=True,
    help="Per axis, the box is the narrowest interval holding this fraction of the CAD vertices.",
)
def cuboid(cad_dir, out_dir, mode, target_vertices, coverage):
    """Build NeMo cuboid meshes from a class's CAD models."""
    from .mesh import make_cuboids, read_off

    try:
        paths = make_cuboids(cad_dir, out_dir, mode=mode, target_vertices=target_vertices, coverage=coverage)
    except ValueError as err:  # bad CAD files: report the file and line, not a traceback
        raise click.ClickException(str(err)) from None
    for path in paths:
        mesh = read_off(path)
        click.echo(f"wrote {path} ({mesh.num_vertices} vertices, {mesh.num_faces} faces)")


@main.command()
@click.option(
    "--out",
    "out_dir",
    required=True,
    type=click.Path(file_okay=False, path_type=str),
    help="Output folder of the prepared dataset (new or empty, or an earlier run to resume).",
)
@click.option(
    "--categories",
    multiple=True,
    metavar="NAME[,NAME...]",
    help="Categories to make (repeat or comma-separate; default: all of car, aeroplane, chair, bottle).",
)
@click.option("--n-train", type=click.IntRange(min=0), default=200, show_default=True, help="Training images per category.")
@click.option(
    "--n-test",
    type=click.IntRange(min=0),
    default=100,
    show_default=True,
    help="Test images per category (each also gets occluded copies L1, L2, L3).",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Master seed; the same seed gives the same images.")
@click.option(
    "--workers", type=click.IntRange(min=1), default=2, show_default=True, help="Rendering processes (1: no subprocesses)."
)
@click.option("--progress/--no-progress", default=True, show_default=True, help="Show a progress bar.")
def synth(out_dir, categories, n_train, n_test, seed, workers, progress):
    """Make the embedded synthetic benchmark (a PASCAL3D+ stand-in with occlusion levels L0-L3)."""
    from .data.synthetic.generate import SynthConfig, generate_synthetic

    names = tuple(n.strip() for item in categories for n in item.split(",") if n.strip())
    try:
        config = SynthConfig(categories=names, n_train=n_train, n_test=n_test, seed=seed).resolved()
        manifest = generate_synthetic(out_dir, config, workers=workers, progress=progress)
    except ValueError as err:  # unknown category, a folder holding something else
        raise click.ClickException(str(err)) from None
    for name, info in sorted(manifest.categories.items()):
        counts = ", ".join(f"{split} {n}" for split, n in sorted(info.splits.items()))
        click.echo(f"{name}: {counts}")
    click.echo(f"wrote {out_dir}")


if __name__ == "__main__":  # python -m nemopose.cli
    main()

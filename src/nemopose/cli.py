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


if __name__ == "__main__":  # python -m nemopose.cli
    main()

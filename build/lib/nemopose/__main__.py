"""``python -m nemopose`` (and ``torchrun -m nemopose``) runs the command line."""

from .cli import main

main()

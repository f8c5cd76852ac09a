"""``PoseConfig``: its torch-free home, its checks, and the tables it must agree with."""

import subprocess
import sys

import pytest

from nemopose.pose import PoseConfig, SolverInputError
from nemopose.pose.config import BACKENDS, INIT_SAMPLES


def test_the_config_names_exactly_the_grids_and_backends_the_solver_has():
    # the config is light (no torch), so it keeps its own lists of choices: they must be the solver's
    from nemopose.pose.grid import INIT_GRIDS
    from nemopose.pose.objective import OBJECTIVE_BACKENDS

    assert sorted(INIT_SAMPLES) == sorted(INIT_GRIDS)
    assert BACKENDS == OBJECTIVE_BACKENDS


def test_pose_config_imports_without_torch():
    code = "import sys, nemopose.pose; nemopose.pose.PoseConfig(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


@pytest.mark.parametrize("value", [0, -1, 1.5, True, "2"])
def test_clutter_centers_must_be_a_whole_number_of_at_least_one(value):
    with pytest.raises(SolverInputError, match=r"clutter_centers must be a whole number >= 1"):
        PoseConfig(clutter_centers=value)
    assert PoseConfig().clutter_centers == 1 and PoseConfig(clutter_centers=3).clutter_centers == 3


def test_the_pose_options_of_the_commands_are_the_config_fields():
    from dataclasses import fields, replace

    from nemopose.cli import _pose_config, main
    from nemopose.settings import flag_name

    on_cli = [f for f in fields(PoseConfig) if f.metadata.get("cli", True)]
    assert [flag_name(f) for f in on_cli] == [
        "--init-samples",
        "--steps",
        "--lr",
        "--clutter",
        "--clutter-centers",
        "--translation",
        "--solver-batch",
        "--backend",
    ]
    translation = {"evaluate": False, "visualize": False, "infer": True}
    for command, default in translation.items():
        params = {p.name: p for p in main.commands[command].params}
        assert sorted(n for n in params if n.startswith("pose_")) == sorted(f"pose_{f.name}" for f in on_cli)
        for f in on_cli:
            assert params[f"pose_{f.name}"].help.startswith(f.metadata["help"]), (command, f.name)
        shown = params["pose_translation"].help
        assert shown.endswith(f"[default: {str(default).lower()}]"), command  # the command's own default
        # nothing given: the config's defaults (and the command's translation)
        assert _pose_config({n: None for n in params if n.startswith("pose_")}, default) == PoseConfig(
            translation=default
        )
    given = {"pose_init_samples": 12, "pose_clutter_centers": 3, "pose_steps": None}
    assert _pose_config(given) == replace(PoseConfig(), init_samples=12, clutter_centers=3)
    from click.testing import CliRunner

    # a choice given on the command line comes back in the field's type
    result = CliRunner().invoke(main, ["evaluate", "--help"])
    assert "--init-samples [1|6|12|36|72|144]" in result.output and "--solver-batch" in result.output


def test_the_command_line_help_imports_no_torch():
    command = [sys.executable, "-X", "importtime", "-m", "nemopose", "--help"]
    out = subprocess.run(command, capture_output=True, text=True, check=True)
    assert " torch" not in out.stderr and "nemopose.pose.config" in out.stderr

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

    flagged = [f for f in fields(PoseConfig) if "flag" in f.metadata]
    assert [f.metadata["flag"] for f in flagged] == [
        "--init-samples", "--steps", "--lr", "--clutter", "--clutter-centers", "--translation", "--solver-batch",
        "--backend",
    ]
    commands = {"evaluate": PoseConfig(), "visualize": PoseConfig(), "infer": PoseConfig(translation=True)}
    for command, config in commands.items():
        params = {p.name: p for p in main.commands[command].params}
        defaults = {name: p.default for name, p in params.items() if name.startswith("pose_")}
        assert _pose_config(defaults) == config, command  # the defaults on the command line are the config's
        for f in flagged:
            assert params[f"pose_{f.name}"].help == f.metadata["help"]
    given = {f"pose_{f.name}": f.default for f in flagged} | {"pose_init_samples": "12", "pose_clutter_centers": 3}
    assert _pose_config(given) == replace(PoseConfig(), init_samples=12, clutter_centers=3)


def test_the_command_line_help_imports_no_torch():
    command = [sys.executable, "-X", "importtime", "-m", "nemopose", "--help"]
    out = subprocess.run(command, capture_output=True, text=True, check=True)
    assert " torch" not in out.stderr and "nemopose.pose.config" in out.stderr

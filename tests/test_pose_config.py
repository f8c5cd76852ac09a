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

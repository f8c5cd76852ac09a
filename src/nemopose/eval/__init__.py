"""Evaluation: pose metrics and tables (``metrics``), the ``evaluate`` run over prepared
test splits with resumable, shardable prediction files (``evaluate``), paired accuracy
differences of two evaluated models with bootstrap intervals (``compare``), the paper's
figure panels (``figures``), and ``visualize`` / ``infer`` / ``estimate_poses`` (``visualize``).

The functions ``evaluate`` and ``visualize`` share their modules' names, so
``import nemopose.eval.evaluate`` gives the function: import what you need from
``nemopose.eval`` itself (everything below), e.g. ``from nemopose.eval import build_solver``."""

from .compare import AccuracyDifference, accuracy_difference, compare_evaluations
from .evaluate import EvalError, EvalSummary, build_solver, evaluate, merge_shards, read_predictions, shard_indices, write_reports
from .metrics import (
    LEVEL_SPLITS,
    PoseMetrics,
    category_table_markdown,
    class_mean,
    metrics_by_category,
    pose_errors,
    summarize,
    table1_markdown,
)
from .visualize import IMAGE_SUFFIXES, estimate_poses, infer, letterbox, visualize

__all__ = [
    "AccuracyDifference",
    "accuracy_difference",
    "compare_evaluations",
    "LEVEL_SPLITS",
    "PoseMetrics",
    "category_table_markdown",
    "class_mean",
    "metrics_by_category",
    "pose_errors",
    "summarize",
    "table1_markdown",
    "EvalError",
    "EvalSummary",
    "build_solver",
    "evaluate",
    "merge_shards",
    "read_predictions",
    "shard_indices",
    "write_reports",
    "infer",
    "estimate_poses",
    "letterbox",
    "IMAGE_SUFFIXES",
    "visualize",
]

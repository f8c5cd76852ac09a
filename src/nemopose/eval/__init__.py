"""Evaluation: pose metrics and tables (``metrics``), the ``evaluate`` run over prepared
test splits with resumable, shardable prediction files (``evaluate``), paired accuracy
differences of two evaluated models with bootstrap intervals (``compare``), the paper's
figure panels (``figures``), ``visualize`` / ``infer`` / ``estimate_poses`` (``visualize``), and
object boxes for ``infer`` from torchvision's COCO detectors (``detect``).

The functions ``evaluate`` and ``visualize`` share their modules' names, so
``import nemopose.eval.evaluate`` gives the function: import what you need from
``nemopose.eval`` itself (everything below), e.g. ``from nemopose.eval import build_solver``."""

from .compare import AccuracyDifference, accuracy_difference, compare_evaluations
from .detect import detect_boxes
from .evaluate import (
    EvalError,
    EvalSummary,
    build_solver,
    combined_tables,
    evaluate,
    merge_shards,
    read_metrics,
    read_predictions,
    shard_indices,
    write_reports,
)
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
from .visualize import IMAGE_SUFFIXES, estimate_poses, infer, letterbox, read_boxes, visualize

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
    "read_metrics",
    "combined_tables",
    "infer",
    "estimate_poses",
    "read_boxes",
    "detect_boxes",
    "letterbox",
    "IMAGE_SUFFIXES",
    "visualize",
]

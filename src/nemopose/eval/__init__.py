"""Evaluation: pose metrics and tables (``metrics``), the prediction store of evaluation
folders with its resumable, shardable loop (``store``), NeMo's evaluation over prepared
test splits (``evaluation``; the baseline's is :mod:`nemopose.baseline.evaluate`), the
reports and tables of evaluation folders (``reports``), paired accuracy differences of two
evaluated models with bootstrap intervals (``compare``), the paper's figure panels
(``figures``; for dataset images, ``visualize``: ``visualization``), poses of plain images,
``infer`` / ``estimate_poses`` (``inference``), object boxes for ``infer`` from torchvision's COCO detectors
(``detect``), and what they share about a trained NeMo model (``nemo``).

Import what you need from ``nemopose.eval`` itself (everything below), e.g.
``from nemopose.eval import build_solver``. Each module is named after what it is, not
after the function it exports, so that no function hides its module."""

from .compare import AccuracyDifference, accuracy_difference, compare_evaluations
from .detect import detect_boxes
from .evaluation import EvalSummary, evaluate
from .inference import IMAGE_SUFFIXES, InferRows, estimate_poses, infer, letterbox, read_boxes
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
from .nemo import build_solver
from .reports import combined_tables, read_metrics, write_reports
from .store import EvalError, PredictionFolder, merge_shards, read_predictions, shard_indices
from .visualization import visualize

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
    "PredictionFolder",
    "build_solver",
    "evaluate",
    "merge_shards",
    "read_predictions",
    "shard_indices",
    "write_reports",
    "read_metrics",
    "combined_tables",
    "infer",
    "InferRows",
    "estimate_poses",
    "read_boxes",
    "detect_boxes",
    "letterbox",
    "IMAGE_SUFFIXES",
    "visualize",
]

"""Evaluation: pose metrics and tables (``metrics``), the ``evaluate`` run over prepared
test splits (``evaluate``), and the paper's figure panels (``figures``)."""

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

__all__ = [
    "LEVEL_SPLITS",
    "PoseMetrics",
    "category_table_markdown",
    "class_mean",
    "metrics_by_category",
    "pose_errors",
    "summarize",
    "table1_markdown",
]

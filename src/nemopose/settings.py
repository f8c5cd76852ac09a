"""Comparing recorded settings, for the resume checks of every layer (a prepared
dataset's manifest, evaluation and inference folders): the first field that differs,
named by its dotted path so that a message can say ``pose.steps: 100 there, 50 now``."""

from __future__ import annotations

__all__ = ["first_difference"]


def first_difference(old: dict, new: dict, prefix: str = ""):
    """``(dotted field name, old value, new value)`` of the first field (in sorted order,
    nested dicts descended into: ``pose.steps``) that differs, or None; a field that one
    side lacks is None there."""
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            return first_difference(a, b, f"{prefix}{key}.")
        return f"{prefix}{key}", a, b
    return None

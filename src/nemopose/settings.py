"""Settings dataclasses, declared once per field, and what is derived from the declarations.

Every settings dataclass of nemopose (:class:`~nemopose.engine.config.TrainConfig`,
:class:`~nemopose.baseline.config.BaselineConfig`,
:class:`~nemopose.data.prepare.PrepareOptions`, :class:`~nemopose.pose.PoseConfig`) declares each
field with :func:`setting`: its type, its default, one line of help and, for a bounded number, its bounds. From that
one declaration come

* the checks of a value (:func:`check_types`, :func:`bound_rules`, :func:`check_ranges`),
  whose :class:`ConfigError` names the field and its flag:
  ``BaselineConfig.epochs (--epochs) must be >= 1; got 0``;
* the command-line options (:func:`click_options`): one per field, the help with the
  default appended, choices from a ``Literal``, and click's range check where the field is
  bounded;
* comparing recorded settings, for the resume checks of every layer (a prepared dataset's
  manifest, evaluation and inference folders): :func:`first_difference` names the first
  field that differs by its dotted path, so that a message can say
  ``pose.steps: 100 there, 50 now``.

This module is light (no torch import) so that ``nemopose --help`` stays fast.
"""

from __future__ import annotations

import functools
import math
import os
import re
import types
import typing
from dataclasses import field, fields
from typing import Literal, Sequence

import click

__all__ = [
    "ConfigError",
    "DEVICES",
    "setting",
    "flag_name",
    "field_label",
    "field_types",
    "check_field_type",
    "check_types",
    "bound_rules",
    "check_ranges",
    "absolute_paths",
    "NAME_RULE",
    "name_problem",
    "check_names",
    "FiniteFloatRange",
    "parse_int_list",
    "click_options",
    "given_options",
    "first_difference",
]

#: The ``device`` choices of every setting and command (auto: CUDA when available).
DEVICES = ("auto", "cpu", "cuda")


class ConfigError(ValueError):
    """A setting is missing, malformed or inconsistent; the message names it."""


def setting(
    default,
    help: str,
    *,
    flag: str | None = None,
    at_least=None,
    above=None,
    at_most=None,
    choices=None,
    cli: bool = True,
):
    """A dataclass field with its command-line help in its metadata.

    Args:
        default: the field's default.
        help: one line saying what the field does (the CLI appends ``[default: ...]``).
        flag: the option name when it is not the field name (``mesh_type`` -> ``mesh``).
        at_least, above, at_most: bounds of a number (``>= at_least``, ``> above``,
            ``<= at_most``), checked by :func:`bound_rules` and, on the command line, by
            the option's click range.
        choices: the values a field that is not a ``Literal`` may take (e.g. the grid
            sizes of an int); the command line offers them as a choice.
        cli: False for a field that no command-line option sets (:func:`click_options`
            leaves it out).
    """
    metadata = {"help": help}
    for key, value in (
        ("flag", flag),
        ("at_least", at_least),
        ("above", above),
        ("at_most", at_most),
        ("choices", choices),
    ):
        if value is not None:
            metadata[key] = value
    if not cli:
        metadata["cli"] = False
    return field(default=default, metadata=metadata)


def flag_name(f) -> str:
    """The command-line flag of a field: ``--batch-size`` (or its ``flag`` metadata)."""
    return "--" + f.metadata.get("flag", f.name).replace("_", "-")


def field_label(owner: str, f) -> str:
    """How an error names a config field: ``TrainConfig.batch_size (--batch-size)``, its
    config key and its command-line flag."""
    return f"{owner}.{f.name} ({flag_name(f)})"


@functools.cache
def field_types(cls) -> dict:
    """The resolved type of every field of the dataclass ``cls`` (annotations evaluated)."""
    return typing.get_type_hints(cls)


# -- checks -----------------------------------------------------------------------------------


def check_field_type(kind, value, where: str) -> None:
    """Raise :class:`ConfigError` unless ``value`` fits the field type ``kind`` (a
    Literal, bool, int, float, str, tuple of ints or tuple of non-empty strings);
    ``where`` names the field in the message. Shared by every settings dataclass."""
    origin = typing.get_origin(kind)
    if origin is Literal:
        if value not in typing.get_args(kind):
            raise ConfigError(f"{where} must be one of {list(typing.get_args(kind))}; got {value!r}")
    elif kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false; got {value!r}")
    elif kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer; got {value!r}")
    elif kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number; got {value!r}")
        if not math.isfinite(value):  # an infinite lr trains to NaN, and no float field means "unbounded"
            raise ConfigError(f"{where} must be a finite number; got {value!r}")
    elif kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string; got {value!r}")
    elif kind == tuple[str, ...]:
        if not isinstance(value, tuple) or any(not isinstance(v, str) or not v for v in value):
            raise ConfigError(f"{where} must be a list of names; got {value!r}")
    elif origin is tuple:
        if not isinstance(value, tuple) or any(isinstance(v, bool) or not isinstance(v, int) for v in value):
            raise ConfigError(f"{where} must be a list of integers; got {value!r}")
    else:  # pragma: no cover - a new field of an unsupported type
        raise TypeError(f"unsupported config field type {kind} for {where}")


def check_types(config) -> None:
    """Check every field of a (frozen) settings dataclass against its type
    (:func:`check_field_type`) and make the float fields floats (JSON and Python may give
    ints). Called by the configs' ``__post_init__``."""
    owner, types = type(config).__name__, field_types(type(config))
    for f in fields(config):
        check_field_type(types[f.name], getattr(config, f.name), field_label(owner, f))
        if types[f.name] is float:
            object.__setattr__(config, f.name, float(getattr(config, f.name)))


def _bound_text(f) -> str | None:
    """The bounds of a field in words (``>= 1``, ``> 0``, ``in [0, 1]``), or None."""
    low, above, high = (f.metadata.get(key) for key in ("at_least", "above", "at_most"))
    if low is not None and high is not None:
        return f"in [{low}, {high}]"
    if low is not None:
        return f">= {low}"
    if above is not None:
        return f"> {above}"
    return None if high is None else f"<= {high}"


def bound_rules(config) -> dict:
    """``{field name: (value within its bounds, the bounds in words)}`` for every bounded
    field of ``config`` (field order), the rules :func:`check_ranges` takes."""
    rules = {}
    for f in fields(config):
        text = _bound_text(f)
        if text is None:
            continue
        value, meta = getattr(config, f.name), f.metadata
        ok = (
            ("at_least" not in meta or value >= meta["at_least"])
            and ("above" not in meta or value > meta["above"])
            and ("at_most" not in meta or value <= meta["at_most"])
        )
        rules[f.name] = (ok, text)
    return rules


def check_ranges(config, rules: dict) -> None:
    """Raise :class:`ConfigError` for the first field of ``rules`` (name -> (ok, the
    rule in words)) that is not ok; the message names the field, its flag and the rule."""
    by_name = {f.name: f for f in fields(config)}
    for name, (ok, rule) in rules.items():
        if not ok:
            where = field_label(type(config).__name__, by_name[name])
            raise ConfigError(f"{where} must be {rule}; got {getattr(config, name)!r}")


def absolute_paths(config, names: Sequence[str]) -> None:
    """Make the path fields ``names`` of a (frozen) config absolute, against the working
    directory, so that a saved ``config.json`` still finds them from another one (empty
    fields stay empty). Called by the configs' ``__post_init__``."""
    for name in names:
        value = getattr(config, name)
        if value:
            object.__setattr__(config, name, os.path.abspath(value))


#: What a category or split name may be: it becomes a folder name (``<root>/<category>/<split>``,
#: ``<out>/predictions/<category>``), so no path separator, no ``..`` and no leading dot.
NAME_RULE = "letters, digits and _ - . +, starting with a letter, digit or _, without '..'"
_NAME = re.compile(r"\w[\w.+-]*")


def name_problem(name) -> str | None:
    """Why ``name`` cannot be a category or split name (:data:`NAME_RULE`), or None."""
    if not isinstance(name, str) or not _NAME.fullmatch(name) or ".." in name:
        return f"{name!r} is not a category or split name ({NAME_RULE}): it names a folder"
    return None


def check_names(config, names: Sequence[str]) -> None:
    """ConfigError naming the field of the first of the name fields ``names`` of a config
    (a str, or a tuple of them; empty: not set) whose value :func:`name_problem` refuses.
    Called by the configs' ``__post_init__``."""
    by_name = {f.name: f for f in fields(config)}
    for name in names:
        value = getattr(config, name)
        for item in value if isinstance(value, tuple) else (value,) if value else ():
            problem = name_problem(item)
            if problem:
                raise ConfigError(f"{field_label(type(config).__name__, by_name[name])}: {problem}")


# -- command-line options -----------------------------------------------------------------


class FiniteFloatRange(click.FloatRange):
    """click's FloatRange without inf and nan (which pass its comparisons), refused
    naming the option."""

    def convert(self, value, param, ctx):
        number = super().convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{number} is not a finite number.", param, ctx)
        return number


def parse_int_list(ctx, param, value):
    """click callback: ``"3,7"`` -> ``(3, 7)``; None stays None (not given)."""
    if value is None:
        return None
    try:
        return tuple(int(v) for v in value.split(",") if v.strip())
    except ValueError:
        raise click.BadParameter(f"expected comma-separated integers; got {value!r}") from None


def _show(value) -> str:
    """A default as the help shows it: ``none`` for empty, lists comma-separated."""
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value) or "none"
    if value == "":
        return "none"
    return str(value).lower() if isinstance(value, bool) else str(value)


def _option_type(f, kind) -> dict:
    """The click ``type`` (and callback, metavar) of a field's option: a Choice for a
    Literal, a range for a bounded number, comma-separated integers for a tuple; an
    optional field (``int | None``) takes its type's."""
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        kind = next(a for a in typing.get_args(kind) if a is not type(None))
    if kind is bool:
        return {}  # a switch
    meta = f.metadata
    bounded = any(key in meta for key in ("at_least", "above", "at_most"))
    low = meta.get("at_least", meta.get("above"))
    if typing.get_origin(kind) is Literal:
        return dict(type=click.Choice(list(typing.get_args(kind))))
    if "choices" in meta:  # offered as text, given back in the field's type
        return dict(type=click.Choice([str(c) for c in meta["choices"]]), callback=_as_choice(kind))
    if kind is int:
        return dict(type=click.IntRange(low, meta.get("at_most"), min_open="above" in meta) if bounded else int)
    if kind is float:
        return dict(type=FiniteFloatRange(low, meta.get("at_most"), min_open="above" in meta) if bounded else float)
    if typing.get_origin(kind) is tuple:
        return dict(type=str, callback=parse_int_list, metavar="N[,N...]")
    return dict(type=str)


def _as_choice(kind):
    """click callback: a choice's text back in the field's type (None stays None)."""
    return lambda ctx, param, value: None if value is None else kind(value)


def click_options(
    cls, defaults, others: dict | None = None, skip: Sequence[str] = (), extra: dict | None = None, prefix: str = ""
):
    """A decorator adding one click option per field of the dataclass ``cls`` (but
    ``skip`` and the fields declared ``cli=False``), in field order.

    Every option defaults to None ("not given"; :func:`given_options` collects the given
    ones); its help is the field's with ``[default: <the value in defaults>]`` and the
    values of the ``others`` (name -> instance, e.g. presets) where they differ (no
    default is shown for a default of None, where the help says what then happens, nor
    for a plain flag). Option names are the field names with dashes (or the ``flag``
    metadata); booleans are ``--x/--no-x`` switches (a plain ``--x`` with ``is_flag`` in
    ``extra``); Literals are choices; bounded numbers are click ranges. ``extra`` (field
    name -> click option arguments) adds to or replaces what is derived, e.g. a parsing
    ``callback`` and ``metavar``. ``prefix`` goes before each option's keyword (``pose_steps``),
    where a command has options of its own of the same names; :func:`given_options` takes it too.
    """
    others, extra = others or {}, extra or {}

    def decorate(func):
        kinds = field_types(cls)
        for f in reversed([f for f in fields(cls) if f.name not in skip and f.metadata.get("cli", True)]):
            value = getattr(defaults, f.name)
            shown = [(n, getattr(o, f.name)) for n, o in others.items()]
            differ = "".join(f"; {n}: {_show(v)}" for n, v in shown if v != value)
            flag, attrs = flag_name(f), {**_option_type(f, kinds[f.name]), **extra.get(f.name, {})}
            switch = kinds[f.name] is bool and not attrs.get("is_flag")
            # a default of None, or a plain flag's (off), goes without saying
            quiet = value is None or attrs.get("is_flag")
            help_text = f.metadata["help"] if quiet else f"{f.metadata['help']} [default: {_show(value)}{differ}]"
            attrs.update(default=None, help=help_text)
            decls = (f"{flag}/--no-{flag[2:]}",) if switch else (flag,)
            func = click.option(*decls, prefix + f.name, **attrs)(func)
        return func

    return decorate


def given_options(cls, options: dict, prefix: str = "") -> dict:
    """The fields of ``cls`` given on the command line: the non-None ``options`` (their
    keywords ``prefix + field name``, as :func:`click_options` named them), by field name."""
    names = {f.name for f in fields(cls)}
    given = {k[len(prefix) :]: v for k, v in options.items() if k.startswith(prefix) and v is not None}
    return {k: v for k, v in given.items() if k in names}


# -- comparing recorded settings ----------------------------------------------------------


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

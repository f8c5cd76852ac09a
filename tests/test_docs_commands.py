"""Every ``nemopose`` command line shown in the README and docs/ names options that exist
(and choices that the option accepts), so the documentation cannot drift from the CLI."""

import re
import shlex
from pathlib import Path

import click
import pytest

from nemopose.cli import main

ROOT = Path(__file__).resolve().parents[1]
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _fenced_lines(text: str):
    """Command lines of the fenced code blocks, continuation lines joined, comments cut."""
    for block in re.findall(r"^```[a-z]*\n(.*?)^```", text, flags=re.S | re.M):
        for line in block.replace("\\\n", " ").splitlines():
            yield line.split(" # ")[0].split("  #")[0]


def _inline_spans(text: str):
    without_blocks = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    return [span.replace("\n", " ") for span in re.findall(r"`([^`]+)`", without_blocks)]


def documented_commands() -> list[tuple[str, list[str]]]:
    """(where, argv after ``nemopose``) of every documented nemopose command line."""
    found = []
    for doc in DOCUMENTS:
        text = doc.read_text(encoding="utf-8")
        for line in [*_fenced_lines(text), *_inline_spans(text)]:
            # "nemopose train ..." or "torchrun ... -m nemopose train ..."
            match = re.search(r"(?:^|\s|-m )nemopose ([a-z].*)$", line.strip())
            if not match:
                continue
            try:
                argv = shlex.split(match.group(1).replace("[", " ").replace("]", " "))
            except ValueError:
                continue
            if argv and argv[0] in main.commands:
                found.append((f"{doc.name}: {line.strip()[:80]}", argv))
    return found


def _resolve(argv: list[str]) -> tuple[click.Command, list[str]]:
    command, rest = main, list(argv)
    while isinstance(command, click.Group) and rest and rest[0] in command.commands:
        command, rest = command.commands[rest[0]], rest[1:]
    return command, rest


def _problems(command: click.Command, args: list[str]) -> list[str]:
    options = {}
    for param in command.params:
        if isinstance(param, click.Option):
            for name in (*param.opts, *param.secondary_opts):
                options[name] = param
    problems = []
    for k, token in enumerate(args):
        if not token.startswith("--") or token == "--":
            continue
        name = token.split("=", 1)[0]
        if name not in options and name != "--help":
            problems.append(f"no option {name}")
            continue
        param = options.get(name)
        if param is not None and isinstance(param.type, click.Choice) and not param.is_flag:
            value = token.split("=", 1)[1] if "=" in token else (args[k + 1] if k + 1 < len(args) else "")
            # placeholders (DIR, cpu|cuda) are not values
            if value and "|" not in value and not value.isupper() and value not in param.type.choices:
                problems.append(f"{name} {value}: not one of {list(param.type.choices)}")
    return problems


COMMANDS = documented_commands()


def test_the_docs_show_every_command():
    shown = {" ".join(argv[:2]) if argv[0] in ("baseline", "prepare") else argv[0] for _, argv in COMMANDS}
    expected = {"synth", "train", "evaluate", "visualize", "infer", "compare", "demo", "cuboid", "baseline train",
                "baseline evaluate", "prepare pascal3d", "prepare objectnet3d"}
    assert expected <= shown, sorted(expected - shown)


@pytest.mark.parametrize("where, argv", COMMANDS, ids=[where for where, _ in COMMANDS])
def test_documented_command_lines_use_options_that_exist(where, argv):
    command, rest = _resolve(argv)
    assert not isinstance(command, click.Group), f"{where}: {argv[0]} needs a subcommand"
    assert not _problems(command, rest), where


def test_the_check_catches_unknown_options_and_choices():
    command, rest = _resolve(["baseline", "train", "--mode", "generic", "--no-such", "1", "--out=x"])
    assert command is main.commands["baseline"].commands["train"]
    assert _problems(command, rest) == ["--mode generic: not one of ['specific', 'general']", "no option --no-such"]

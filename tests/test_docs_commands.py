"""Every ``nemopose`` command line shown in the README and docs/ names options that exist
(and choices that the option accepts), and a whole line its required options, so the
documentation cannot drift from the CLI."""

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
    for block in re.findall(r"^```[^\n]*\n(.*?)^```", text, flags=re.S | re.M):
        for line in block.replace("\\\n", " ").splitlines():
            yield line.split(" # ")[0].split("  #")[0]


def _inline_spans(text: str):
    without_blocks = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    return [span.replace("\n", " ") for span in re.findall(r"`([^`]+)`", without_blocks)]


def documented_commands() -> list[tuple[str, list[str]]]:
    """(where, argv after ``nemopose``) of every documented nemopose command line in code
    (fenced blocks and inline spans); ``bash dev.sh demo ...`` counts as ``nemopose demo ...``."""
    found = []
    for doc in DOCUMENTS:
        text = doc.read_text(encoding="utf-8")
        for code in [*_fenced_lines(text), *_inline_spans(text)]:
            for line in re.split(r"&&|;", code):
                # "nemopose train ...", "torchrun ... -m nemopose train ..." or "bash dev.sh demo ..."
                line = re.sub(r"\bdev\.sh demo\b", "nemopose demo", line.strip())
                match = re.search(r"(?:^|\s|-m )nemopose ([a-z].*)$", line)
                if match:
                    found.append((f"{doc.name}: {line[:80]}", match.group(1).replace("[", " ").replace("]", " ")))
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
            # placeholders (DIR, cpu|cuda, <name>, $VAR) are not values
            placeholder = "|" in value or value.isupper() or value.startswith(("<", "$"))
            choices = list(param.type.choices)
            if not param.type.case_sensitive:
                value, choices = value.lower(), [c.lower() for c in choices]
            if value and not placeholder and value not in choices:
                problems.append(f"{name} {value}: not one of {list(param.type.choices)}")
    # a whole command line (three options or more, nothing left out with "...") names the required ones;
    # shorter spans are fragments of the prose ("`nemopose train --config RUN/config.json`")
    given = {token.split("=", 1)[0] for token in args if token.startswith("--")}
    if len(given) >= 3 and "..." not in args and "--help" not in given:
        for param in command.params:
            if isinstance(param, click.Option) and param.required and not set(param.opts) & given:
                problems.append(f"missing the required {param.opts[0]}")
    return problems


COMMANDS = documented_commands()


def test_the_docs_show_every_command():
    shown = set()
    for _, line in COMMANDS:
        words = line.split()
        shown.add(" ".join(words[:2]) if words[0] in ("baseline", "prepare") else words[0])
    expected = {
        "synth",
        "train",
        "evaluate",
        "visualize",
        "infer",
        "detect",
        "table",
        "compare",
        "demo",
        "cuboid",
        "baseline train",
        "baseline evaluate",
        "prepare pascal3d",
        "prepare objectnet3d",
    }
    assert expected <= shown, sorted(expected - shown)


@pytest.mark.parametrize("where, line", COMMANDS, ids=[where for where, _ in COMMANDS])
def test_documented_command_lines_use_options_that_exist(where, line):
    argv = shlex.split(line)  # a line the shell could not split is an error too
    assert argv[0] in main.commands, f"{where}: no command {argv[0]!r}"
    command, rest = _resolve(argv)
    assert not isinstance(command, click.Group), f"{where}: {argv[0]} needs a subcommand"
    assert not _problems(command, rest), where


def test_the_check_catches_unknown_options_and_choices():
    command, rest = _resolve(["baseline", "train", "--mode", "generic", "--no-such", "1", "--out=x"])
    assert command is main.commands["baseline"].commands["train"]
    assert _problems(command, rest) == [
        "--mode generic: not one of ['specific', 'general', 'starmap']",
        "no option --no-such",
        "missing the required --data",
    ]
    # a whole line without a required option (the demo's second draw, documented without --out once)
    command, rest = _resolve(["synth", "--seed", "1", "--n-train", "0", "--n-test", "300"])
    assert _problems(command, rest) == ["missing the required --out"]
    assert not _problems(command, ["--seed", "1"])  # a fragment of the prose

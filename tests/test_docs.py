"""The documentation's figures say where they come from, and the script that regenerates them runs real commands.

Every markdown table in README.md and docs/*.md is preceded, within the 3 non-empty lines before it, by a line
naming the command that made it (a backticked `primeify ...` command, or examples/results.sh), unless it is marked
as no measurement (`NOT_MEASURED` on one of those lines: option lists, reference tables). README.md stays a page
one reads in five minutes. examples/results.sh, which regenerates the figures, calls only commands and flags that
`primeify` has.
"""

from __future__ import annotations

import argparse
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "examples" / "results.sh"
README_LINES = 250
NOT_MEASURED = "<!-- not a measurement"  # e.g. `<!-- not a measurement: the options of ... -->` above the table
LOOKBACK = 3  # non-empty lines before a table that may name its command
COMMAND = re.compile(r"`(?:[^`]*\s)?primeify [a-z]|examples/results\.sh")  # a backticked command may wrap
SHELL_OPERATORS = {">", ">>", "2>", "2>&1", "|", "&&", "||", ";", "&"}


def markdown_files() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def table_problems(text: str) -> list[str]:
    """One line per markdown table of ``text`` (a block of lines starting with ``|``, outside code fences) that no
    command line or `NOT_MEASURED` marker precedes within `LOOKBACK` non-empty lines."""
    problems: list[str] = []
    lines = text.splitlines()
    fenced = False
    previous = ""  # the line before the current one, inside a table or not
    for number, line in enumerate(lines, 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
        starts = not fenced and line.startswith("|") and not previous.startswith("|")
        previous = "" if fenced else line
        if not starts:
            continue
        before = [s for s in lines[:number - 1] if s.strip()][-LOOKBACK:]
        if not any(COMMAND.search(s) or NOT_MEASURED in s for s in before):
            problems.append(f"line {number}: a table with no command (a backticked `primeify ...` or "
                            f"examples/results.sh) in the {LOOKBACK} non-empty lines before it, and no "
                            f"'{NOT_MEASURED} ... -->' marker: {line[:60]!r}")
    return problems


def file_problems(path: Path) -> list[str]:
    return [f"{path.name} {problem}" for problem in table_problems(path.read_text(encoding="utf-8"))]


def readme_problems(text: str) -> list[str]:
    problems = []
    if len(text.splitlines()) > README_LINES:
        problems.append(f"README.md has {len(text.splitlines())} lines, more than {README_LINES}: move the detail to docs/")
    if "../shared" in text:
        problems.append("README.md links to ../shared, which readers of the repository do not have")
    return problems


def script_commands(text: str) -> list[list[str]]:
    """The arguments of every `primeify` call in a bash script: after the word ``primeify``, up to a shell operator
    (continued lines joined, comments dropped; words with a shell expansion, which only the shell can read, left out)."""
    joined = re.sub(r"\\\n", " ", text)
    calls = []
    for line in joined.splitlines():
        if line.lstrip().startswith("#") or "primeify" not in line:
            continue
        try:
            words = shlex.split(line, comments=True)
        except ValueError:  # an unbalanced quote: a string of a heredoc, not a command
            continue
        for i, word in enumerate(words):
            if word != "primeify":
                continue
            args = []
            for arg in words[i + 1:]:
                if arg in SHELL_OPERATORS or arg.startswith((">", "2>")):
                    break
                if "$" not in arg:
                    args.append(arg)
            calls.append(args)
    return calls


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def command_problems(calls: list[list[str]], parser: argparse.ArgumentParser) -> list[str]:
    """A problem for each call whose subcommand `primeify` does not have, or that its parser refuses."""
    problems = []
    known = subcommands(parser)
    for args in calls:
        shown = shlex.join(["primeify", *args])
        if not args or args[0] not in known:
            problems.append(f"{shown}: no such command (primeify has {', '.join(sorted(known))})")
            continue
        nested = subcommands(known[args[0]])
        if nested and len(args) > 1 and not args[1].startswith("-") and args[1] not in nested:
            problems.append(f"{shown}: `{args[0]}` has no action {args[1]!r} ({', '.join(sorted(nested))})")
            continue
        try:
            parser.parse_args(args)
        except SystemExit:
            problems.append(f"{shown}: refused by primeify's argument parser")
    return problems


def primeify_parser() -> argparse.ArgumentParser:
    from primeify.cli import _build_parser

    return _build_parser()


# --- the checks on the repository ---


@pytest.mark.parametrize("path", markdown_files(), ids=lambda p: p.name)
def test_every_table_names_the_command_that_made_it(path):
    assert file_problems(path) == []


def test_the_readme_is_a_short_page():
    assert readme_problems((ROOT / "README.md").read_text(encoding="utf-8")) == []


def test_results_script_runs_only_real_commands_and_flags(capsys):
    calls = script_commands(RESULTS.read_text(encoding="utf-8"))
    assert {args[0] for args in calls} >= {"convert", "eval", "analyze", "bench"}, calls
    assert command_problems(calls, primeify_parser()) == []
    capsys.readouterr()  # argparse's messages for a refused call


# --- the checks can fail ---


def test_a_table_without_its_command_is_found(tmp_path):
    bad = tmp_path / "bad.md"
    bad.write_text("# Results\n\nSome prose.\n\n| views | AUC@30 |\n| --- | --- |\n| 8 | 0.90 |\n")
    problems = file_problems(bad)
    assert len(problems) == 1 and problems[0].startswith("bad.md line 5:"), problems


def test_a_command_too_far_above_the_table_does_not_count():
    text = "`primeify eval --backbone vggt`\n\none\n\ntwo\n\nthree\n\n| a |\n| --- |\n"
    assert len(table_problems(text)) == 1


def test_a_named_command_a_results_script_or_the_marker_makes_a_table_good():
    table = "| a | b |\n| --- | --- |\n| 1 | 2 |\n"
    for lead in ("Made by `primeify eval --backbone pi3 --views 8`:", "Made by examples/results.sh:",
                 "<!-- not a measurement: options -->", "`torchrun --nproc_per_node 2 -m primeify convert ...`"):
        assert table_problems(f"{lead}\n\n{table}") == [], lead


def test_tables_in_code_fences_and_table_rows_are_not_tables_of_their_own():
    text = "```\n| not a table |\n```\n\n`primeify bench`\n| a |\n| --- |\n| 1 |\n|  | 2 |\n\nprose\n\n| b |\n"
    problems = table_problems(text)
    assert len(problems) == 1 and "'| b |'" in problems[0], problems


def test_a_long_readme_and_a_link_to_shared_are_found():
    assert len(readme_problems("line\n" * (README_LINES + 1))) == 1
    assert len(readme_problems("see [notes](../shared/notes.md)\n")) == 1
    assert readme_problems("line\n" * README_LINES) == []


def test_unknown_commands_actions_and_flags_are_found(capsys):
    script = ("set -euo pipefail\n# primeify nothing: a comment\n"
              "out x.txt primeify evaluate --backbone vggt\n"
              "primeify teacher fit --backbone vggt --out runs/t\n"
              "primeify eval --backbone vggt --no-such-flag > \"$OUT/eval.txt\"\n"
              "primeify convert --backbone pi3 \\\n  --out runs/demo-pi3 --overwrite 2>&1\n"
              "primeify bench layer --tokens 1024 --repeats 1\n")
    calls = script_commands(script)
    assert [args[0] for args in calls] == ["evaluate", "teacher", "eval", "convert", "bench"]
    assert calls[3] == ["convert", "--backbone", "pi3", "--out", "runs/demo-pi3", "--overwrite"]
    problems = command_problems(calls, primeify_parser())
    capsys.readouterr()
    assert len(problems) == 3, problems
    assert "no such command" in problems[0] and "no action 'fit'" in problems[1] and "refused" in problems[2]

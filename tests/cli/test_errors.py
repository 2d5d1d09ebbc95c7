"""How `primeify.cli.main` reports errors: a named error (bad input, a runtime failure) or an error of the OS in one
line with its exit code; any other exception, a bug, propagates out of `main` with its traceback; --debug and
PRIMEIFY_DEBUG=1 print the traceback of a named error too."""

import errno
import os
import subprocess
import sys

import pytest

from primeify.cli import main


def reported(capsys: pytest.CaptureFixture[str]) -> str:
    """stderr, checked to be the one message of a reported error: no traceback."""
    err = capsys.readouterr().err
    assert err.startswith("primeify: error: ") and "Traceback" not in err, err
    return err


def exit_code(argv: list[str]) -> int:
    """main's exit code, returned or (for a usage error, through argparse) raised as SystemExit."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def test_an_unknown_recipe_is_bad_input(capsys):
    assert main(["recipes", "show", "nosuch"]) == 2
    assert "nosuch: no shipped recipe of that name" in reported(capsys)


def test_a_missing_data_folder_is_bad_input(tmp_path, capsys):
    argv = ["convert", "--backbone", "vggt", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "run")]
    assert main(argv) == 2
    assert f"--data {tmp_path / 'nothing'}: no such folder" in reported(capsys)


def test_an_out_folder_holding_a_run_is_bad_input(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "summary.json").write_text("{}")
    assert main(["convert", "--backbone", "vggt", "--out", str(tmp_path / "run")]) == 2
    assert "already holds a run (summary.json)" in reported(capsys)


def test_a_device_the_machine_lacks_is_a_runtime_failure_and_a_malformed_one_bad_usage(capsys):
    layer = ["bench", "layer", "--tokens", "8", "--dim", "8", "--heads", "2"]
    assert main([*layer, "--device", "cuda:99"]) == 1
    assert "--device cuda:99: torch sees" in reported(capsys)
    assert exit_code([*layer, "--device", "cud"]) == 2
    assert "--device cud: Expected one of cpu, cuda" in reported(capsys)


def test_an_error_of_the_os_is_a_runtime_failure(monkeypatch, capsys):
    def full(*args):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "recipes")

    monkeypatch.setattr("primeify.pipeline.recipe.list_recipes", full)
    assert main(["recipes", "list"]) == 1
    assert "No space left on device" in reported(capsys)


@pytest.mark.parametrize("bug", [ValueError("bug"), TypeError("bug"), RuntimeError("bug"), FileNotFoundError("bug"),
                                 OSError("bug")])
def test_a_plain_exception_inside_a_command_is_a_bug_and_propagates(bug, monkeypatch, capsys):
    """Builtins that the CLI once reported as bad input: raised by the code itself (an OSError without errno too)."""
    def broken(*args):
        raise bug

    monkeypatch.setattr("primeify.pipeline.recipe.list_recipes", broken)
    with pytest.raises(type(bug), match="bug"):
        main(["recipes", "list"])
    assert "primeify: error" not in capsys.readouterr().err


def test_a_bug_in_inspect_propagates(monkeypatch):
    def broken(*args):
        raise TypeError("bug")

    monkeypatch.setattr("primeify.model.inspection.inspect", broken)
    with pytest.raises(TypeError, match="bug"):
        main(["inspect", "--backbone", "vggt"])


def test_the_console_shows_a_bugs_traceback_and_exits_1():
    code = ("import sys, primeify.pipeline.recipe as recipe\n"
            "def broken(): raise ValueError('bug')\n"
            "recipe.list_recipes = broken\n"
            "from primeify.cli import main\n"
            "sys.exit(main(['recipes', 'list']))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 1 and "Traceback" in result.stderr and "ValueError: bug" in result.stderr, result.stderr


@pytest.mark.parametrize("argv", [["--debug", "recipes", "show", "nosuch"], ["recipes", "show", "nosuch", "--debug"]])
def test_debug_shows_the_traceback_of_a_named_error(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and "RecipeError" in err
    assert err.split("Traceback")[1].count("primeify: error: nosuch is invalid") == 1  # the line follows the traceback


@pytest.mark.parametrize("value,shown", [("1", True), ("0", False), ("", False)])
def test_primeify_debug_shows_the_traceback_of_a_named_error(value, shown, monkeypatch, capsys):
    monkeypatch.setenv("PRIMEIFY_DEBUG", value)
    assert exit_code(["bench", "--frames", "1"]) == 2  # a usage error: no --backbone
    err = capsys.readouterr().err
    assert ("Traceback" in err and "UsageError" in err) == shown
    assert "primeify: error: bench needs --backbone" in err


def test_the_errors_that_replaced_builtins_are_still_those_builtins():
    from primeify.errors import InputError, InputNotFoundError, MissingPackageError, RunExistsError

    assert issubclass(InputError, ValueError) and issubclass(InputNotFoundError, FileNotFoundError)
    assert issubclass(RunExistsError, FileExistsError) and issubclass(MissingPackageError, ImportError)

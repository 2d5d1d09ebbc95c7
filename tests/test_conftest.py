"""The suite's own temp hygiene: a test that leaves files in the temp folder fails, naming them."""

from pathlib import Path

pytest_plugins = ["pytester"]

CONFTEST = Path(__file__).with_name("conftest.py")


def test_a_test_that_leaves_temp_files_behind_fails_and_they_are_removed(pytester):
    pytester.makeconftest(CONFTEST.read_text())
    pytester.makepyfile(test_temp='''
import tempfile


def test_leaks_a_folder():
    tempfile.mkdtemp(prefix="leaked-")


def test_cleans_up(tmp_path):
    with tempfile.TemporaryDirectory():
        (tmp_path / "result.txt").write_text("kept under tmp_path")
''')
    result = pytester.runpytest_subprocess()
    result.assert_outcomes(passed=2, errors=1)
    result.stdout.fnmatch_lines(["*ERROR at teardown of test_leaks_a_folder*",
                                 "*the test left leaked-* in the temp folder*"])

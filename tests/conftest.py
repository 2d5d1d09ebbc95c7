import shutil
import sys
import tempfile
from pathlib import Path

import pytest

# Test modules in sub-folders import the shared references in tests/helpers.py.
sys.path.insert(0, str(Path(__file__).parent))


# Folders that tools keep in the temp folder for good, moved to the run's own: torchrun's log folder per launch
# (it never removes them) and the cache torch makes when torch._dynamo is imported.
TOOL_FOLDERS = {"PET_LOG_DIR": "torchrun-logs", "TORCHINDUCTOR_CACHE_DIR": "torchinductor"}


@pytest.fixture(scope="session")
def session_temp(tmp_path_factory):
    """The temp folder of the whole run, for tempfile in this process and (TMPDIR) in every subprocess: a folder
    of pytest's base temp, which pytest removes after a passing run (tmp_path_retention_policy), as it does
    every tmp_path."""
    folder = tmp_path_factory.mktemp("system-temp", numbered=False)
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("TMPDIR", str(folder))
        patch.setattr(tempfile, "tempdir", str(folder))
        for variable, name in TOOL_FOLDERS.items():
            patch.setenv(variable, str(tmp_path_factory.mktemp(name, numbered=False)))
        yield folder


@pytest.fixture(autouse=True)
def no_temp_leftovers(session_temp):
    """Fail a test that leaves anything in the temp folder (mkdtemp, NamedTemporaryFile(delete=False), caches):
    each run used to leave hundreds of MB in the system's. Tests write under tmp_path."""
    yield
    left = sorted(session_temp.iterdir())
    for path in left:
        shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
    if left:
        pytest.fail(f"the test left {', '.join(p.name for p in left)} in the temp folder; write under tmp_path, or "
                    "remove what it makes (tempfile.TemporaryDirectory, a subprocess's own temp files)")

"""A plain `pip install .` must carry every subpackage, the adapters, the recipes and the trained teachers, and
primeify's version is the one its metadata states."""

import importlib.metadata
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import primeify
from primeify.cli import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_holds_every_package_and_recipe(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(ROOT)],
                   check=True, capture_output=True, timeout=600)
    names = zipfile.ZipFile(next(tmp_path.glob("primeify-*.whl"))).namelist()
    expected = {f"primeify/{p.relative_to(ROOT / 'primeify').as_posix()}" for p in (ROOT / "primeify").rglob("*.py")}
    expected |= {f"primeify/adapters/{p.name}" for p in (ROOT / "adapters").glob("*.py")}
    expected |= {f"primeify/recipes/{p.name}" for p in (ROOT / "recipes").glob("*.yaml")}
    weights = ROOT / "primeify" / "teachers" / "weights"
    shipped = {f"primeify/teachers/weights/{p.relative_to(weights).as_posix()}" for p in weights.glob("*/*")}
    assert {"primeify/teachers/weights/vggt-s/model.safetensors", "primeify/teachers/weights/pi3-s/card.json"} <= shipped
    expected |= shipped
    assert expected - set(names) == set()
    assert not any(n.startswith("adapters/") for n in names)  # never a top-level `adapters` module


def test_version_is_read_from_the_installed_metadata(capsys):
    assert primeify.__version__ == importlib.metadata.version("primeify")
    with pytest.raises(SystemExit):
        main(["--version"])
    assert capsys.readouterr().out == f"primeify {primeify.__version__}\n"


def test_version_of_a_source_tree_never_installed_says_so():
    script = ("import importlib.metadata as m\n"
              "def missing(name): raise m.PackageNotFoundError(name)\n"
              "m.version = missing\n"
              "import primeify; print(primeify.__version__)")
    out = subprocess.run([sys.executable, "-c", script], check=True, capture_output=True, text=True, timeout=300).stdout
    assert out == "0+unknown\n"

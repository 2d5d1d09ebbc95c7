"""`read_state_dict` on files that are no checkpoint: a named error (exit 2 in the CLI) naming the file and the fix."""

import struct

import pytest
import torch
from safetensors.torch import save_file

from primeify import WeightsError
from primeify.adapters.base import read_state_dict
from primeify.cli import main


def truncated_safetensors(path):
    save_file({"w": torch.zeros(64)}, path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def bad_header_safetensors(path):
    save_file({"w": torch.zeros(64)}, path)
    data = path.read_bytes()
    size = struct.unpack("<Q", data[:8])[0]
    path.write_bytes(data[:8] + b"{" * size + data[8 + size:])  # the length is right, the JSON is not


def text_as_pt(path):
    path.write_text("these are not weights\n")


def truncated_pt(path):
    torch.save({"w": torch.zeros(64)}, path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


DAMAGED = [("weights.safetensors", truncated_safetensors), ("weights.safetensors", bad_header_safetensors),
           ("model.pt", text_as_pt), ("model.pt", truncated_pt)]


@pytest.mark.parametrize("name, damage", DAMAGED, ids=[d.__name__ for _, d in DAMAGED])
def test_an_unreadable_weights_file_is_a_named_error_with_the_fix(tmp_path, name, damage):
    damage(tmp_path / name)
    with pytest.raises(WeightsError, match=rf"{name} is not a .*; download or save it again .* pass another --weights"):
        read_state_dict(tmp_path / name)
    with pytest.raises(WeightsError, match=name):  # found in a checkpoint folder the same way
        read_state_dict(tmp_path, names=(name,))


@pytest.mark.parametrize("name, damage", DAMAGED, ids=[d.__name__ for _, d in DAMAGED])
def test_the_cli_refuses_unreadable_weights_with_exit_2_and_no_traceback(tmp_path, name, damage, capsys):
    damage(tmp_path / name)
    code = main(["inspect", "--backbone", "da3", "--weights", str(tmp_path / name), "--preset", "da3-small"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith(f"primeify: error: {tmp_path / name} is not a ") and "Traceback" not in err
    assert len(err.splitlines()) == 1

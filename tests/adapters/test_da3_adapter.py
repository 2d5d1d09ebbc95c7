"""The da3 adapter on the real Depth Anything 3 network (PyPI depth-anything-3, da3-small, random weights)."""

import copy
import json
import subprocess
import sys

import pytest
import torch
from safetensors.torch import save_file, save_model
from torch import nn
from torch.testing import assert_close

pytest.importorskip("depth_anything_3.cfg")

from adapter_checks import assert_outputs_equal
from depth_anything_3.cfg import create_object, load_config  # noqa: E402
from depth_anything_3.model.dinov2.vision_transformer import vit_small  # noqa: E402
from depth_anything_3.registry import MODEL_REGISTRY  # noqa: E402

import primeify  # noqa: E402
import primeify.twins.pi3 as pi3_twin  # noqa: E402
from primeify import BackboneMismatchError  # noqa: E402
from primeify.adapters import detect_adapter, get_adapter  # noqa: E402
from primeify.adapters.da3 import GLOBAL_PRESETS, LOCAL_ONLY_PRESETS  # noqa: E402
from primeify.cli import main  # noqa: E402
from primeify.twins import vggt as vggt_twin  # noqa: E402
from primeify.twins import vggt_omega as omega_twin  # noqa: E402

ADAPTER = get_adapter("da3")
SMALL_TARGETS = [f"backbone.pretrained.blocks.{i}.attn" for i in (5, 7, 9, 11)]


@pytest.fixture(scope="module")
def pristine():
    return ADAPTER.tiny_model(seed=0)


@pytest.fixture
def net(pristine):
    return copy.deepcopy(pristine)


def images(views=2, size=28, seed=1):
    return torch.rand(1, views, 3, size, size, generator=torch.Generator().manual_seed(seed))


def outputs(model, x):
    with torch.no_grad():
        return ADAPTER.forward(model, x)


class Holder(nn.Module):
    """Shaped like the user-facing ``DepthAnything3`` wrapper: the network as ``.model``."""

    def __init__(self, model, model_name=None):
        super().__init__()
        self.model = model
        self.model_name = model_name


def test_targets_are_the_global_blocks_of_the_backbone(net):
    assert detect_adapter(net).name == "da3"
    assert ADAPTER.targets(net) == SMALL_TARGETS
    assert ADAPTER.targets(Holder(net)) == ["model." + t for t in SMALL_TARGETS]


@pytest.mark.parametrize("alt_start", [4, 3])  # 3: odd like da3-giant's 13, whose first global block is alt_start
def test_targets_mirror_the_blocks_the_backbone_runs_globally(alt_start):
    torch.manual_seed(0)
    vit = vit_small(patch_size=14, depth=8, alt_start=alt_start, qknorm_start=alt_start, rope_start=alt_start).eval()
    views, tokens = 2, 1 + 2 * 2
    global_blocks = []
    for i, block in enumerate(vit.blocks):  # global blocks see (B, S*P, C), frame blocks (B*S, P, C)
        block.register_forward_pre_hook(lambda m, args, kw, i=i: global_blocks.append(i)
                                        if args[0].shape[:2] == (1, views * tokens) else None, with_kwargs=True)
    with torch.no_grad():
        vit.get_intermediate_layers(images(views), [7])
    assert ADAPTER.targets(vit) == [f"blocks.{i}.attn" for i in global_blocks]
    assert global_blocks == [i for i in range(8) if i >= alt_start and i % 2]


def test_forward_normalises_and_runs_a_wrapper_through_its_network(net):
    x = images()
    mean, std = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1), torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)
    with torch.no_grad():
        expected = net((x - mean) / std)
    direct, through_holder = outputs(net, x), outputs(Holder(net), x)
    for key in direct:
        assert torch.equal(direct[key], expected[key]) and torch.equal(through_holder[key], expected[key])
    holder = Holder(net)
    primeify.wrap(holder)
    assert list(primeify.prime_layers(holder)) == ["model." + t for t in SMALL_TARGETS]
    assert_outputs_equal(outputs(holder, x), direct)


def test_attention_mask_is_broadcast_over_heads_as_upstream(net):
    attn = net.backbone.pretrained.blocks[5].attn
    x, pos = torch.randn(2, 10, 384), torch.randint(0, 2, (2, 10, 2))
    mask = torch.rand(2, 10, 10) > 0.3
    mask[..., 0] = True  # no fully masked row
    with torch.no_grad():
        expected = attn(x, pos=pos, attn_mask=mask)
        primeify.wrap(net)
        assert_close(net.backbone.pretrained.blocks[5].attn(x, pos, mask), expected, atol=1e-6, rtol=0)


def test_presets_without_global_attention_are_refused_clearly():
    config = load_config(MODEL_REGISTRY["da3metric-large"])
    config.net.name = "vits"  # the backbone only, at the small width: alt_start stays -1
    model = nn.Module()
    model.backbone = create_object(config.net)
    assert ADAPTER.detect(model) and ADAPTER.targets(model) == []
    for backbone in ("da3", None):
        with pytest.raises(BackboneMismatchError, match=r"no global attention.*alt_start = -1.*da3metric-large.*da3-small"):
            primeify.wrap(model, backbone)
    with pytest.raises(BackboneMismatchError, match=r"preset 'da3mono-large'"):
        primeify.wrap(Holder(model, "da3mono-large"))


def test_preset_lists_match_the_upstream_configs():
    assert set(GLOBAL_PRESETS) | set(LOCAL_ONLY_PRESETS) == set(MODEL_REGISTRY)
    for preset in MODEL_REGISTRY:
        if preset.startswith("da3nested"):
            continue  # inherits da3-giant (anyview) and da3metric-large (metric)
        has_global = load_config(MODEL_REGISTRY[preset]).net.alt_start != -1
        assert has_global == (preset in GLOBAL_PRESETS), preset


def test_no_false_positives_between_da3_pi3_and_vggt_like_models(net):
    for other in (pi3_twin.tiny(seed=0), vggt_twin.tiny(seed=0), omega_twin.tiny(seed=0)):
        assert not ADAPTER.detect(other)
    assert not any(get_adapter(name).detect(net) for name in ("vggt", "vggt-omega", "pi3"))
    with pytest.raises(BackboneMismatchError, match=r"'pi3' was named.*DepthAnything3Net.*looks like a da3 model"):
        primeify.wrap(net, "pi3")
    assert not primeify.prime_layers(net)
    with pytest.raises(BackboneMismatchError, match=r"'da3' was named.*Pi3 with top-level children.*looks like a pi3 model"):
        primeify.wrap(pi3_twin.tiny(seed=0), "da3")


@pytest.mark.parametrize("wrapper", [True, False])  # the wrapper's ``model.`` keys and the bare network's
def test_build_from_a_saved_folder_gives_identical_outputs(net, tmp_path, wrapper):
    # save_pretrained's writer: each tied tensor of the DualDPT head is stored under one name only
    save_model(Holder(net) if wrapper else net, str(tmp_path / "model.safetensors"))
    (tmp_path / "config.json").write_text(json.dumps({"model_name": "da3-small"}))
    torch.manual_seed(5)  # other random weights before the load
    built = ADAPTER.build(tmp_path)
    assert type(built) is type(net) and not built.training
    x = images()
    got, expected = outputs(built, x), outputs(net, x)
    assert all(torch.equal(got[k], expected[k]) for k in expected)


def test_build_from_a_file_needs_a_preset_that_agrees(net, tmp_path):
    file = tmp_path / "weights.safetensors"
    save_model(net, str(file))
    with pytest.raises(ValueError, match="preset='da3-small'"):
        ADAPTER.build(file)
    with pytest.raises(ValueError, match="unknown Depth Anything 3 preset 'da3-tiny'; known: da3-base"):
        ADAPTER.build(file, preset="da3-tiny")
    built = ADAPTER.build(file, preset="da3-small")
    assert torch.equal(built.backbone.pretrained.blocks[5].attn.qkv.weight, net.backbone.pretrained.blocks[5].attn.qkv.weight)
    (tmp_path / "config.json").write_text(json.dumps({"model_name": "da3-small"}))
    (tmp_path / "model.safetensors").write_bytes(file.read_bytes())
    with pytest.raises(ValueError, match="preset 'da3-base' was named, but .* says 'da3-small'"):
        ADAPTER.build(tmp_path, preset="da3-base")


def test_checkpoint_of_another_backbone_names_missing_and_unexpected_keys(tmp_path):
    save_file(pi3_twin.tiny(seed=0).state_dict(), tmp_path / "model.safetensors")
    with pytest.raises(BackboneMismatchError, match=r"da3 \(da3-small\).*missing keys \d+ \(.*unexpected keys \d+ \("):
        ADAPTER.build(tmp_path, preset="da3-small")


def test_build_without_upstream_names_the_install_command(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "depth_anything_3.cfg", None)
    with pytest.raises(ImportError, match=r"pip install --no-deps depth-anything-3==0\.1\.1"):
        ADAPTER.tiny_model()


@pytest.mark.parametrize("size, expected", [((504, 504), (504, 504)), ((1080, 1920), (280, 504)),
                                            ((480, 640), (378, 504)), ((1920, 1080), (504, 280))])
def test_target_size_follows_the_longest_side_rule(size, expected):
    assert ADAPTER.target_size(*size) == expected


def test_tokens_per_frame_and_preprocess():
    assert ADAPTER.tokens_per_frame() == 1297
    assert ADAPTER.tokens_per_frame(28, 42) == 1 + 2 * 3
    out = ADAPTER.preprocess(torch.rand(2, 3, 1080, 1920))
    assert out.shape == (2, 3, 280, 504) and 0 <= float(out.min()) and float(out.max()) <= 1


BENCH = ["--fractions", "0.5,0.25,0.25", "--frames", "1", "--repeats", "1", "--warmup", "0", "--height", "28",
         "--width", "28", "--no-flops", "--min-tokens", "0", "--json"]


@pytest.mark.slow
def test_json_output_of_inspect_eval_and_bench_parses(net, tmp_path, capsys):
    result = subprocess.run([sys.executable, "-m", "primeify", "inspect", "--backbone", "da3", "--json"],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert json.loads(result.stdout)["targets"] == 4
    assert "INFO" not in result.stderr and "Warning" not in result.stderr  # upstream's log lines: --verbose only
    primeify.wrap(net, "da3")  # an artifact of the tiny random da3-small, seed 0, as the demo's record names it
    primeify.save(net, tmp_path / "artifact", summary={"teacher": {"kind": "random", "tiny_seed": 0}})
    capsys.readouterr()
    assert main(["eval", "--backbone", "da3", "--artifact", str(tmp_path / "artifact"), "--samples", "1",
                 "--views", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["backbone"] == "da3"
    assert main(["bench", "--backbone", "da3", *BENCH]) == 0
    assert len(json.loads(capsys.readouterr().out)["rows"]) == 1


def test_a_checkpoint_file_loads_from_the_command_line_with_preset(net, tmp_path, capsys):
    file = tmp_path / "weights.safetensors"
    save_model(net, str(file))
    capsys.readouterr()
    assert main(["inspect", "--backbone", "da3", "--weights", str(file), "--json"]) == 2
    assert "--preset NAME" in capsys.readouterr().err
    assert main(["inspect", "--backbone", "da3", "--weights", str(file), "--preset", "da3-small", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["model"] == f"checkpoint {file} (preset da3-small)"
    with pytest.raises(SystemExit) as exit_info:
        main(["inspect", "--backbone", "da3", "--weights", str(file), "--preset", "da3-tiny"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "invalid choice: 'da3-tiny'" in err and all(p in err for p in GLOBAL_PRESETS)
    # an artifact distilled from the file names it; its preset comes with the command again
    primeify.wrap(net, "da3")
    primeify.save(net, tmp_path / "artifact", summary={"teacher": {"kind": "checkpoint", "weights": str(file)}})
    bench = ["bench", "--backbone", "da3", "--artifact", str(tmp_path / "artifact"), *BENCH[2:]]
    assert main(bench) == 2 and "--preset NAME" in capsys.readouterr().err
    assert main([*bench, "--preset", "da3-small"]) == 0
    assert json.loads(capsys.readouterr().out)["rows"][0]["frames"] == 1


@pytest.mark.slow
def test_convert_takes_a_checkpoint_file_with_preset_and_the_artifact_remembers_it(net, tmp_path, capsys):
    file = tmp_path / "weights.safetensors"
    save_model(net, str(file))
    out = tmp_path / "run"
    fast = ["--recipe", "demo", "data.num_scenes=2", "data.val_samples=1", "data.views=2", "data.height=28", "data.width=28",
            "distill.stage1.epochs=1", "distill.stage2.epochs=1"]
    assert main(["convert", "--backbone", "da3", "--weights", str(file), "--out", str(out), *fast]) == 2
    assert "--preset NAME" in capsys.readouterr().err and not out.exists()
    assert main(["convert", "--backbone", "da3", "--weights", str(file), "--preset", "da3-small", "--out", str(out),
                 *fast]) == 0
    assert json.loads((out / "summary.json").read_text())["teacher"]["preset"] == "da3-small"
    capsys.readouterr()
    assert main(["bench", "--backbone", "da3", "--artifact", str(out), *BENCH[2:]]) == 0  # no --preset again
    assert json.loads(capsys.readouterr().out)["rows"][0]["frames"] == 1

"""bfloat16 autocast on the CPU (what `bench --dtype auto` picks on CPUs with native bf16): Prime stays
correct, with its saliencies in float32."""

import torch

import primeify
from primeify.adapters import get_adapter
from primeify.data.synthetic import SyntheticScenes
from primeify.teachers import pretrained


def test_routed_prime_under_cpu_bf16_autocast_matches_float32():
    torch.manual_seed(0)
    adapter = get_adapter("vggt")
    model = primeify.wrap(pretrained("vggt"), "vggt")  # the trained teacher: attention is not uniform
    primeify.set_policy(model, "routed")
    images = SyntheticScenes(1, 8, 84, 112, seed=1)[0]["images"][None]
    layers = primeify.prime_layers(model).values()
    with torch.inference_mode():
        full = adapter.forward(model, images)
        modes32 = torch.stack([layer.last_modes for layer in layers])
        with torch.autocast("cpu", dtype=torch.bfloat16):
            half = adapter.forward(model, images)
        modes16 = torch.stack([layer.last_modes for layer in layers])
    assert all(layer.last_saliency.dtype == torch.float32 for layer in layers)
    assert (modes16 == modes32).float().mean() >= 0.9  # bf16 q and k move only saliencies near a threshold
    for key in ("depth", "world_points"):
        err = (half[key].float() - full[key]).norm() / full[key].norm()
        assert err < 0.05, (key, float(err))


def test_a_bfloat16_model_trains_and_saves_float32_routers_and_surrogates(tmp_path):
    import json

    from helpers import GLOBAL_TARGETS, TinyAlternating
    from safetensors.torch import load_file

    from primeify.distill.trainer import Distiller
    from primeify.model.export import CONFIG_NAME, WEIGHTS_NAME
    from primeify.pipeline.recipe import validate_recipe

    torch.manual_seed(0)
    model = primeify.wrap(TinyAlternating().eval().to(torch.bfloat16), "generic", config={"targets": GLOBAL_TARGETS})
    layers = primeify.prime_layers(model)
    assert {p.dtype for layer in layers.values() for p in layer.prime_parameters().values()} == {torch.float32}
    primeify.set_policy(model, "fixed", fractions=(0.25, 0.5, 0.25))
    x = torch.randn(2, 2, 9, 32, dtype=torch.bfloat16)
    with torch.no_grad():
        assert model(x).dtype == torch.bfloat16  # the routed layers answer in the model's dtype
    model.to(torch.bfloat16)  # a cast after wrapping casts the new weights too: the Distiller makes them float32 again
    recipe = validate_recipe({"backbone": "generic", "distill": {"checkpoint_every": 100, "stage1": {"epochs": 1},
                              "stage2": {"epochs": 1}}})
    data = [{"images": torch.randn(2, 9, 32, generator=torch.Generator().manual_seed(i)).bfloat16()} for i in range(2)]
    Distiller(model, lambda m, images: {"out": m(images)}, data, recipe["distill"], tmp_path / "run", batch_size=2).fit()
    assert {p.dtype for layer in layers.values() for p in layer.prime_parameters().values()} == {torch.float32}
    assert {p.dtype for layer in layers.values() for p in layer.base.parameters()} == {torch.bfloat16}
    primeify.save(model, tmp_path / "artifact")
    assert json.loads((tmp_path / "artifact" / CONFIG_NAME).read_text())["weights_dtype"] == "float32"
    assert {t.dtype for t in load_file(tmp_path / "artifact" / WEIGHTS_NAME).values()} == {torch.float32}

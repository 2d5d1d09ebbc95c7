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

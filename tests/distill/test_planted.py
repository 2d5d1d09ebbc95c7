"""Proof that distillation learns: stage 1 on a planted teacher routes heads to their planted kind."""

import torch
from planted import FRAMES, PLANTED_MODES, SIDE, PlantedTeacher

import primeify
from primeify.data.synthetic import SyntheticScenes
from primeify.distill.trainer import Distiller
from primeify.layers.modes import SURROGATE
from primeify.pipeline.recipe import validate_recipe


def per_head_errors(layer, x):
    """Relative error of surrogate and of mean pooling against exact attention, per head (B, H)."""
    q, k, v = layer.spec.qkv(layer.base, x, {"pos": None})
    B, H, N, d = v.shape
    exact = torch.nn.functional.scaled_dot_product_attention(q, k, v)
    r, _ = layer.router(q, k)
    surrogate = layer.surrogate(v.reshape(B * H, N, d), r.reshape(B * H, N), torch.arange(H).repeat(B)).view(B, H, N, d)
    mean = v.mean(dim=2, keepdim=True).expand_as(v)

    def err(y):
        return ((y - exact).norm(dim=(-1, -2)) / exact.norm(dim=(-1, -2))).detach()

    return err(surrogate), err(mean)


def test_stage1_routes_planted_heads_to_their_kind(tmp_path):
    torch.manual_seed(0)
    model = PlantedTeacher().eval()
    primeify.wrap(model, "generic", config={"targets": ["blocks.0.attn"], "dropout": 0.0})
    recipe = validate_recipe({"backbone": "generic", "distill": {
        "checkpoint_every": 1000, "stage1": {"epochs": 30, "lr": 1e-2}, "stage2": {"epochs": 0}}})
    scenes = SyntheticScenes(16, FRAMES, SIDE, SIDE, seed=1)
    train = [{"images": scenes[i]["images"]} for i in range(len(scenes))]  # rendered once, not every epoch
    Distiller(model, lambda m, x: {"out": m(x)}, train, recipe["distill"], tmp_path, batch_size=4).fit()

    held_out = torch.stack([SyntheticScenes(8, FRAMES, SIDE, SIDE, seed=2)[i]["images"] for i in range(8)])
    primeify.set_policy(model, "routed")  # the paper's thresholds, 0.01 and 0.2
    layer = model.blocks[0].attn
    with torch.no_grad():
        model(held_out)
        modes = layer.last_modes  # (8, 6)
        planted = torch.tensor(PLANTED_MODES).expand_as(modes)
        accuracy = float((modes == planted).float().mean())
        print("saliency per head", layer.last_saliency.mean(0).tolist(), "accuracy", accuracy)
        assert accuracy >= 0.9, (modes.tolist(), layer.last_saliency.tolist())
        surrogate_err, mean_err = per_head_errors(layer, model.tokens(held_out))
    selective = [h for h, m in enumerate(PLANTED_MODES) if m == SURROGATE]
    print("selective heads: surrogate error", surrogate_err[:, selective].mean().item(),
          "mean error", mean_err[:, selective].mean().item())
    assert float(surrogate_err[:, selective].mean()) <= 0.5 * float(mean_err[:, selective].mean())

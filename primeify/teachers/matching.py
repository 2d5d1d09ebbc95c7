"""Correspondence supervision: teach a few global-attention heads to look where each patch reappears.

Trained from scratch on a few thousand scenes, a teacher's global attention never discovers
cross-view matching by itself: depth comes out fine (one view suffices) while the camera head
settles on the mean pose of the training set, whatever the images. Upstream VGGT brings matching
from its DINOv2 initialisation and trains a tracking head on ground-truth tracks; the teachers have
neither. The synthetic ground truth gives the exact answer instead: every patch centre's world
point, projected into each other view and checked against that view's depth for occlusion, names
the patch it reappears in. A cross-entropy on the first ``heads`` heads of every global layer,
over the patches of each other view, pulls those heads onto the true correspondence; the rest of
the network learns to read poses from what they return (the patch embedding carries positions,
`primeify.twins.stem`). The supervised heads also become the selective heads Prime must keep exact.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..layers.spec import AttentionSpec, BoundCall

__all__ = ["patch_correspondences", "AttentionTaps"]

_OCCLUSION = 0.03  # a projected point this much (relative) behind the depth seen there is hidden


@torch.no_grad()
def patch_correspondences(batch: dict[str, Tensor], patch: int) -> Tensor:
    """For each patch of each view, the patch of every other view showing the same point, or -1.

    Args:
        batch: ``world_points`` (B, S, H, W, 3), ``valid`` and ``depth`` (B, S, H, W), ``intrinsics``
            (B, S, 3, 3), ``extrinsics`` (B, S, 3, 4) world-to-camera (`primeify.data.synthetic`).
        patch: the patch size p; the grid is (H / p, W / p), patches row-major.

    Returns:
        (B, S, S, h * w) int64: entry [b, s, t, i] is the index in view t of the patch that contains
        patch i of view s's centre point, -1 where t == s, the point is invalid (sky), falls outside
        view t, or is occluded there.
    """
    points, valid, depth = batch["world_points"].float(), batch["valid"], batch["depth"].float()
    B, S, H, W = valid.shape
    h, w = H // patch, W // patch
    centre = slice(patch // 2, h * patch, patch), slice(patch // 2, w * patch, patch)
    X = points[:, :, centre[0], centre[1]].reshape(B, S, h * w, 3)  # (B, S, hw, 3)
    seen = valid[:, :, centre[0], centre[1]].reshape(B, S, h * w)
    R, t = batch["extrinsics"][..., :3].float(), batch["extrinsics"][..., 3].float()  # (B, T, 3, 3), (B, T, 3)
    cam = torch.einsum("btij,bsnj->bstni", R, X) + t[:, None, :, None]  # (B, S, T, hw, 3) in camera t
    K = batch["intrinsics"].float()[:, None, :, None]  # (B, 1, T, 1, 3, 3)
    z = cam[..., 2]
    u = K[..., 0, 0] * cam[..., 0] / z.clamp_min(1e-6) + K[..., 0, 2]  # pixel (row v, column u) = (i, j)
    v = K[..., 1, 1] * cam[..., 1] / z.clamp_min(1e-6) + K[..., 1, 2]
    col, row = u.round().long(), v.round().long()
    inside = (z > 1e-3) & (col >= 0) & (col < w * patch) & (row >= 0) & (row < h * patch)
    col, row = col.clamp(0, W - 1), row.clamp(0, H - 1)
    frame = torch.arange(S, device=X.device)[None, None, :, None].expand_as(row)  # (B, S, T, hw): view t
    batch_index = torch.arange(B, device=X.device)[:, None, None, None].expand_as(row)
    there = depth[batch_index, frame, row, col]  # the depth view t sees at that pixel
    visible = valid[batch_index, frame, row, col] & ((z - there).abs() <= _OCCLUSION * there)
    other = ~torch.eye(S, dtype=torch.bool, device=X.device)[None, :, :, None]
    keep = seen[:, :, None] & inside & visible & other
    return torch.where(keep, (row // patch) * w + col // patch, -1)


class AttentionTaps:
    """Forward pre-hooks on attention modules that keep each call's input, to recompute q and k.

    Args:
        modules: (module, its `AttentionSpec`) per global-attention layer to supervise.
        heads: how many heads of each layer (the first ones) are supervised.
        special: special tokens before the patches in each view's block of tokens.
    """

    def __init__(self, modules: list[tuple[nn.Module, AttentionSpec]], heads: int, special: int) -> None:
        self.heads, self.special = heads, special
        self._calls: list[tuple[nn.Module, AttentionSpec, Tensor, BoundCall]] = []
        self._handles = [module.register_forward_pre_hook(self._hook(module, spec), with_kwargs=True)
                         for module, spec in modules]

    def _hook(self, module: nn.Module, spec: AttentionSpec) -> Any:
        def keep(_: nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
            if module.training:  # evaluation passes need no supervision
                x, call = spec.bind(args, kwargs)
                self._calls.append((module, spec, x, call))
        return keep

    def loss(self, targets: Tensor) -> Tensor:
        """Cross-entropy of the supervised heads' attention over each other view's patches against
        ``targets`` (`patch_correspondences`), over the calls since the last `loss` (then forgotten).

        Averaged per sample over its correspondences, then over the batch and the layers: a batch split
        across processes averages to the loss of the whole batch on one.
        """
        calls, self._calls = self._calls, []
        if not calls:
            raise RuntimeError("no attention call was recorded: run the model in training mode first")
        B, S, _, hw = targets.shape
        count = (targets >= 0).flatten(1).sum(1).clamp_min(1)  # (B,)
        total = targets.new_zeros((), dtype=torch.float32)
        for module, spec, x, call in calls:
            q, k, _ = spec.qkv(module, x, call)  # (B, H, S * P, d)
            q, k = (a[:, :self.heads].unflatten(2, (S, -1))[:, :, :, self.special:] for a in (q, k))  # (B, n, S, hw, d)
            logits = torch.einsum("bnsid,bntjd->bnstij", q.float(), k.float()) * spec.scale(module)  # (B, n, S, T, hw, hw)
            n = logits.shape[1]
            ce = F.cross_entropy(logits.reshape(-1, hw), targets[:, None].expand(B, n, S, S, hw).reshape(-1),
                                 ignore_index=-1, reduction="none").reshape(B, -1)  # 0 where ignored
            total = total + (ce.sum(1) / (count * n)).mean()
        return total / len(calls)

    def remove(self) -> None:
        for handle in self._handles:
            handle.remove()
        self._calls = []

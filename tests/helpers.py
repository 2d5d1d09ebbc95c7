"""Independent float64 references and a tiny model, written plainly (per head) for the tests."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from primeify.layers.reference import ReferenceAttention, grid_positions


def ref_router_head(q: Tensor, k: Tensor, w_tanh: Tensor, w_sigmoid: Tensor, w_out: Tensor) -> tuple[Tensor, Tensor]:
    """The paper's router for one head: q, k (N, d) -> routing vector r (N,), saliency s."""
    gated = torch.tanh(q @ w_tanh) * torch.sigmoid(q @ w_sigmoid)  # (N, hidden)
    alpha = torch.softmax(gated @ w_out, dim=0)  # (N,)
    q_pool = (alpha[:, None] * q).sum(dim=0)  # (d,)
    r = torch.softmax(k @ q_pool / math.sqrt(q.shape[-1]), dim=0)
    return r, r.max()


def ref_surrogate_head(v: Tensor, r: Tensor, surrogate: nn.Module, h: int) -> Tensor:
    """The paper's surrogate for one head, with two plain MLPs rebuilt from the fused parameters."""
    hidden = surrogate.hidden
    context = r @ v  # (d,)
    z = torch.cat([v, context.expand_as(v)], dim=-1)  # (N, 2d)
    fc1 = torch.cat([surrogate.fc1_v[h], surrogate.fc1_c[h]], dim=0)  # (2d, 2 * hidden)
    b1 = surrogate.fc1_bias[h]

    def mlp(cols: slice, w2: Tensor, b2: Tensor) -> Tensor:
        return F.gelu(z @ fc1[:, cols] + b1[cols]) @ w2 + b2

    gamma = torch.sigmoid(mlp(slice(0, hidden), surrogate.fc2_gamma[h], surrogate.fc2_bias[h, 0]))
    delta = mlp(slice(hidden, 2 * hidden), surrogate.fc2_delta[h], surrogate.fc2_bias[h, 1])
    return context + gamma * delta


def ref_exact_head(q: Tensor, k: Tensor, v: Tensor) -> Tensor:
    attn = torch.softmax(q @ k.T / math.sqrt(q.shape[-1]), dim=-1)  # (N, N)
    return attn @ v


def ref_qkv(base: ReferenceAttention, x: Tensor, pos: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """q, k, v (B, H, N, d) of a ReferenceAttention, recomputed from its weights."""
    B, N, C = x.shape
    H, d = base.num_heads, base.head_dim
    qkv = x @ base.qkv.weight.T + base.qkv.bias  # (B, N, 3C)
    q, k, v = (qkv[..., i * C:(i + 1) * C].reshape(B, N, H, d).transpose(1, 2) for i in range(3))
    if isinstance(base.q_norm, nn.LayerNorm):
        q = F.layer_norm(q, (d,), base.q_norm.weight, base.q_norm.bias, base.q_norm.eps)
        k = F.layer_norm(k, (d,), base.k_norm.weight, base.k_norm.bias, base.k_norm.eps)
    if base.rope is not None and pos is not None:
        q, k = base.rope(q, pos), base.rope(k, pos)
    return q, k, v


def randomize_(module: nn.Module, seed: int = 0, std: float = 0.3) -> nn.Module:
    """Give every parameter random values (zero-initialised ones included) so all paths matter."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=torch.float64).to(p.dtype) * std)
    return module


def rot_axis_angle(axis, deg: float) -> Tensor:
    """Rodrigues' formula, float64."""
    k = torch.tensor(axis, dtype=torch.float64)
    k = k / k.norm()
    kx = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=torch.float64)
    a = math.radians(deg)
    return torch.eye(3, dtype=torch.float64) + math.sin(a) * kx + (1 - math.cos(a)) * kx @ kx


def random_rotations(n: int, gen: torch.Generator) -> Tensor:
    """``n`` random rotations (n, 3, 3), float64."""
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, generator=gen, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[:, None, :]
    return q * torch.linalg.det(q)[:, None, None]  # det +1


def random_w2c(n: int, gen: torch.Generator) -> Tensor:
    """``n`` random rigid world-to-camera extrinsics (n, 3, 4), float64."""
    return torch.cat([random_rotations(n, gen), torch.randn(n, 3, 1, generator=gen, dtype=torch.float64)], -1)


class Block(nn.Module):
    """Pre-norm transformer block around one attention module."""

    def __init__(self, dim: int, heads: int, **kw) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = ReferenceAttention(dim, heads, **kw)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, x: Tensor, pos: Tensor | None = None) -> Tensor:
        x = x + self.attn(self.norm1(x), pos=pos)
        return x + self.mlp(self.norm2(x))


class TinyAlternating(nn.Module):
    """Frame blocks (even) and global blocks (odd) over (B, S, P, C) tokens, like Pi3's decoder."""

    def __init__(self, dim: int = 32, heads: int = 4, depth: int = 4, grid: int = 3, **kw) -> None:
        super().__init__()
        self.grid = grid
        self.blocks = nn.ModuleList(Block(dim, heads, **kw) for _ in range(depth))
        self.head = nn.Linear(dim, 3)

    def forward(self, tokens: Tensor) -> Tensor:
        B, S, P, C = tokens.shape
        pos = grid_positions(B, S, self.grid, P // self.grid)
        x = tokens
        for i, block in enumerate(self.blocks):
            if i % 2 == 0:  # frame attention: (B*S, P, C)
                x = block(x.reshape(B * S, P, C), pos=pos[:, :P].repeat(S, 1, 1).reshape(B * S, P, 2))
            else:  # global attention: (B, S*P, C)
                x = block(x.reshape(B, S * P, C), pos=pos)
        return self.head(x.reshape(B, S, P, C))


GLOBAL_TARGETS = [r"re:blocks\.\d*[13579]\.attn"]


def slow_routing_on_a_fake_clock(monkeypatch, seconds: float = 0.05) -> None:
    """The model benchmark's timer faked (1 ms a reading) and every routed layer call made ``seconds`` slower on
    it: tests of what the benchmark does with timings must not depend on how busy the machine is."""
    from types import SimpleNamespace

    from primeify.bench import model as bench_module
    from primeify.layers.attention import PrimeAttention

    clock = [0.0]

    def perf_counter() -> float:
        clock[0] += 1e-3
        return clock[0]

    routed = PrimeAttention._routed

    def slow_routed(self, *args):
        clock[0] += seconds
        return routed(self, *args)

    monkeypatch.setattr(bench_module, "time", SimpleNamespace(perf_counter=perf_counter))
    monkeypatch.setattr(PrimeAttention, "_routed", slow_routed)


def kill_at_checkpoint(command: list[str], out, step: int, timeout: float = 300) -> None:
    """Run ``command`` (a training that writes ``out/train/checkpoint-<step>/``) and SIGKILL it once that checkpoint
    is complete: the crash a resume must survive."""
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + timeout
    while not (Path(out) / "train" / f"checkpoint-{step}" / "trainer_state.json").exists():
        assert proc.poll() is None and time.time() < deadline, "the run ended before its checkpoint"
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()

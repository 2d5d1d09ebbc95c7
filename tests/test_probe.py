"""Probe rows: the estimated errors of the cheap modes, against a float64 computation written per row."""

import math

import torch
from torch.testing import assert_close

from primeify.probe import probe_errors, probe_indices


def test_probe_rows_spread_over_the_sequence_and_take_every_token_when_few():
    assert probe_indices(100, 5).tolist() == [0, 25, 50, 74, 99]
    assert probe_indices(4, 64).tolist() == [0, 1, 2, 3]


def test_probe_errors_match_a_per_row_float64_reference():
    g = torch.Generator().manual_seed(0)
    B, H, N, d, C = 2, 3, 40, 8, 24
    q, k, v = (torch.randn(B, H, N, d, generator=g) for _ in range(3))
    w = torch.randn(C, H * d, generator=g)
    scale, rows, stride = d ** -0.5, 10, 4
    got = probe_errors(q, k, v, scale, w, rows=rows, stride=stride)
    index = probe_indices(N, rows)
    for b in range(B):
        for h in range(H):
            qh, kh, vh, wh = q[b, h].double(), k[b, h].double(), v[b, h].double(), w[:, h * d:(h + 1) * d].double()
            errors = {"mean": 0.0, "strided": 0.0}
            energy = 0.0
            for i in index.tolist():
                weights = torch.softmax(qh[i] @ kh.T * scale, dim=0)
                exact = weights @ vh
                kept = list(range(0, N, stride))
                sw = torch.exp(qh[i] @ kh[kept].T * scale) * stride  # each kept key stands for `stride` keys
                strided = (sw / sw.sum()) @ vh[kept]
                errors["mean"] += float(((exact - vh.mean(0)) @ wh.T).square().sum()) / rows
                errors["strided"] += float(((exact - strided) @ wh.T).square().sum()) / rows
                energy += float((exact @ wh.T).square().sum()) / rows
            for mode, value in errors.items():
                assert math.isclose(float(got[mode][b, h]), value, rel_tol=1e-4), (mode, b, h)
                assert math.isclose(float(got[f"{mode}_relative"][b, h]), value / energy, rel_tol=1e-4)


def test_a_head_that_attends_uniformly_costs_nothing_on_mean_pooling():
    q = torch.zeros(1, 1, 16, 4)  # every logit 0: uniform attention, exactly the mean of V
    v = torch.randn(1, 1, 16, 4)
    got = probe_errors(q, torch.randn(1, 1, 16, 4), v, 0.5)
    assert_close(got["mean"], torch.zeros(1, 1), atol=1e-10, rtol=0)

import math

import pytest
import torch

from mvs_pipeline.models.loss import gt_bins, mvster_loss, sinkhorn_wasserstein


def _onehot_log(idx, D):
    p = torch.full((len(idx), D), 0.0)
    p[torch.arange(len(idx)), torch.tensor(idx)] = 1.0
    return torch.log(p)


def test_sinkhorn_zero_for_identical_and_grows_with_distance():
    D = 8
    q = _onehot_log([3], D)
    assert sinkhorn_wasserstein(q, q).item() == pytest.approx(0.0, abs=1e-6)
    dists = [sinkhorn_wasserstein(_onehot_log([j], D), q).item() for j in range(3, 8)]
    assert dists == pytest.approx([0, 1, 2, 3, 4], abs=1e-5)
    # identical smooth distributions: entropic OT approaches 0 as eps shrinks
    p = torch.log_softmax(torch.randn(4, D), dim=1)
    assert sinkhorn_wasserstein(p, p, eps=0.02, iters=200).max().item() < 0.05


def test_sinkhorn_equals_expected_bin_distance_for_onehot_target():
    torch.manual_seed(0)
    logits = torch.randn(16, 8)
    p = torch.softmax(logits, 1)
    gt = torch.randint(0, 8, (16,))
    expect = (p * (torch.arange(8)[None] - gt[:, None]).abs()).sum(1)
    for iters in (3, 10):
        got = sinkhorn_wasserstein(torch.log_softmax(logits, 1), _onehot_log(gt.tolist(), 8), eps=1.0, iters=iters)
        assert torch.allclose(got, expect, atol=1e-5)


def test_sinkhorn_gradients_finite_and_gradcheck():
    logits = torch.randn(3, 4, dtype=torch.float64, requires_grad=True)
    target = _onehot_log([0, 2, 3], 4).double()
    loss = sinkhorn_wasserstein(torch.log_softmax(logits, 1), target).sum()
    loss.backward()
    assert torch.isfinite(logits.grad).all() and logits.grad.abs().sum() > 0
    soft = torch.log_softmax(torch.randn(3, 4, dtype=torch.float64), 1)
    assert torch.autograd.gradcheck(lambda x: sinkhorn_wasserstein(torch.log_softmax(x, 1), soft, iters=5),
                                    (logits.detach().requires_grad_(),), eps=1e-6, atol=1e-5)


def _fake_out(D=4, H=4, W=4, peak=None):
    hyp = torch.linspace(5.0, 2.0, D).reshape(1, D, 1, 1).expand(1, D, H, W).contiguous()
    logits = torch.zeros(1, D, H, W)
    if peak is not None:
        logits[:, peak] = 50.0
    logits.requires_grad_()
    lp = torch.log_softmax(logits, 1)
    stage = {"hypotheses": hyp, "log_probabilities": lp, "probabilities": lp.exp(), "depth": hyp[:, 0]}
    return {"stages": [stage]}, logits


def test_mvster_loss_terms_and_masking():
    out, logits = _fake_out(peak=1)
    gt = torch.full((1, 4, 4), 4.0)  # nearest hypothesis index 1 (5, 4, 3, 2)
    assert gt_bins(out["stages"][0]["hypotheses"], gt).eq(1).all()
    total, terms = mvster_loss(out, gt, torch.ones(1, 4, 4, dtype=torch.bool), stage_weights=(1.0,))
    assert total.item() == pytest.approx(0.0, abs=1e-4)
    out, logits = _fake_out(peak=3)
    total, terms = mvster_loss(out, gt, torch.ones(1, 4, 4, dtype=torch.bool), stage_weights=(1.0,))
    assert total.item() == pytest.approx(2.0, abs=1e-3)
    assert terms["stage1"] == pytest.approx(2.0, abs=1e-3) and terms["out_of_range"] == 0.0
    total.backward()
    assert torch.isfinite(logits.grad).all()
    # an empty mask gives a zero loss that still back-propagates
    out, logits = _fake_out()
    total, terms = mvster_loss(out, gt, torch.zeros(1, 4, 4, dtype=torch.bool), stage_weights=(1.0,))
    total.backward()
    assert total.item() == 0.0 and math.isfinite(logits.grad.sum().item())
    # out-of-range GT is counted, not dropped
    out, _ = _fake_out()
    _, terms = mvster_loss(out, torch.full((1, 4, 4), 20.0), torch.ones(1, 4, 4, dtype=torch.bool),
                           stage_weights=(1.0,))
    assert terms["out_of_range"] == 1.0


def test_support_restricted_sinkhorn_equals_full_problem():
    from mvs_pipeline.models.loss import sinkhorn_wasserstein_to_bin

    torch.manual_seed(1)
    logp = torch.log_softmax(torch.randn(20, 8, dtype=torch.float64), 1)
    bins = torch.randint(0, 8, (20,))
    full = sinkhorn_wasserstein(logp, _onehot_log(bins.tolist(), 8).double(), eps=1.0, iters=10)
    assert torch.allclose(sinkhorn_wasserstein_to_bin(logp, bins, eps=1.0, iters=10), full, atol=1e-9)

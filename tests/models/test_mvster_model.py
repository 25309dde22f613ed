import math
from pathlib import Path

import pytest
import torch
from mvster_helpers import model_pair, randomise_batchnorm, scene_batch

from mvs_pipeline.models.aggregation import aggregate, depth_attention, group_correlation
from mvs_pipeline.models.mvster import MVSTER
from mvs_pipeline.models.regularization import Reg2D

OFFICIAL_KEYS = Path(__file__).resolve().parents[2].parent / "shared" / "reference" / "mvster_official_state_dict.txt"


def _n_params(model):
    return sum(p.numel() for p in model.parameters())


def test_parameter_counts():
    assert _n_params(MVSTER()) == 983_804
    assert _n_params(MVSTER(mono=True)) == 1_009_119
    # hypotheses and views do not change the network
    assert _n_params(MVSTER(ndepths=(4, 4, 2, 2), attn_temp=1.0)) == 983_804


def _official_shapes() -> dict[str, tuple[int, ...]]:
    if not OFFICIAL_KEYS.is_file():
        pytest.skip(f"official state-dict listing not found at {OFFICIAL_KEYS}")
    shapes = {}
    for line in OFFICIAL_KEYS.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        name, shape, _dtype = line.split("\t")
        shapes[name] = tuple(int(x) for x in shape.strip("()").split(",") if x.strip())
    return shapes


def test_official_state_dict_loads_strictly():
    shapes = _official_shapes()
    assert len(shapes) == 348
    g = torch.Generator().manual_seed(0)
    sd = {k: (torch.randint(0, 100, s, generator=g) if k.endswith("num_batches_tracked")
              else torch.rand(s, generator=g) + 0.1) for k, s in shapes.items()}
    mono = MVSTER(mono=True)
    mono.load_state_dict(sd, strict=True)
    assert torch.equal(mono.reg[2].conv4.conv.weight, sd["reg.2.conv4.conv.weight"])
    no_mono = {k: v for k, v in sd.items() if not k.startswith("mono_depth_decoder.")}
    MVSTER().load_state_dict(no_mono, strict=True)  # the released DTU checkpoint's layout
    with pytest.raises(RuntimeError):
        MVSTER().load_state_dict(sd, strict=True)


def test_state_dict_names_do_not_depend_on_options():
    a = MVSTER(mono=True).state_dict()
    b = MVSTER(mono=True, ndepths=(4, 4, 2, 2), impl="reference").state_dict()
    assert {k: v.shape for k, v in a.items()} == {k: v.shape for k, v in b.items()}


@pytest.mark.parametrize("size,views,batch", [((64, 64), 2, 1), ((64, 128), 3, 1), ((128, 64), 2, 2)])
def test_output_shapes(size, views, batch):
    H, W = size
    model = MVSTER().eval()
    images = torch.rand(batch, views, 3, H, W)
    K = torch.tensor([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]]).expand(batch, views, 3, 3)
    T = torch.eye(4).repeat(batch, views, 1, 1)
    T[:, :, 0, 3] = torch.arange(views, dtype=torch.float32) * 0.1
    with torch.inference_mode():
        out = model(images, K, T, torch.full((batch,), 1.0), torch.full((batch,), 4.0))
    assert out["depth"].shape == (batch, H, W)
    assert out["confidence"].shape == (batch, H, W)
    assert len(out["stages"]) == 4
    for st, D, scale in zip(out["stages"], (8, 8, 4, 4), (8, 4, 2, 1), strict=True):
        assert st["hypotheses"].shape == (batch, D, H // scale, W // scale)
        assert st["probabilities"].shape == (batch, D, H // scale, W // scale)
        assert st["depth"].shape == (batch, H // scale, W // scale)
        assert torch.allclose(st["probabilities"].sum(1), torch.ones(1), atol=1e-5)
    # each stage may reach half a bin beyond the previous range (official behaviour): bound in 1/depth
    step1 = (1.0 - 0.25) / 7
    inv = 1.0 / out["depth"]
    assert ((inv >= 0.25 - 0.6 * step1) & (inv <= 1.0 + 0.6 * step1)).all()
    assert ((out["confidence"] > 0) & (out["confidence"] <= 1)).all()


@pytest.mark.parametrize("H,W", [(64, 100), (96, 128), (128, 160)])
def test_non_multiple_of_64_rejected(H, W):
    model = MVSTER().eval()
    with pytest.raises(ValueError, match="multiples of 64"):
        model(torch.rand(1, 2, 3, H, W), torch.eye(3).expand(1, 2, 3, 3), torch.eye(4).expand(1, 2, 4, 4),
              torch.tensor([1.0]), torch.tensor([2.0]))


def test_bad_shapes_rejected():
    model = MVSTER().eval()
    with pytest.raises(ValueError, match="at least one source"):
        model(torch.rand(1, 1, 3, 64, 64), torch.eye(3).expand(1, 1, 3, 3), torch.eye(4).expand(1, 1, 4, 4),
              torch.tensor([1.0]), torch.tensor([2.0]))
    with pytest.raises(ValueError, match="K must be"):
        model(torch.rand(1, 2, 3, 64, 64), torch.eye(3).expand(1, 3, 3, 3), torch.eye(4).expand(1, 2, 4, 4),
              torch.tensor([1.0]), torch.tensor([2.0]))


def test_attention_sums_to_one_over_depth():
    torch.manual_seed(0)
    B, C, G, D, H, W = 1, 16, 4, 6, 5, 7
    ref = torch.rand(B, C, H, W)
    warped = torch.rand(B, C, D, H, W)
    cor = group_correlation(ref, warped, G)
    assert cor.shape == (B, G, D, H, W)
    assert torch.allclose(cor[:, 1], (ref[:, 4:8, None] * warped[:, 4:8]).mean(1), atol=1e-6)
    att = depth_attention(cor, 2.0)
    assert torch.allclose(att.sum(1), torch.ones(B, H, W), atol=1e-6)
    # through the aggregation of two views (identity warps): attention per view sums to 1 and the
    # cost is the attention-weighted mean of the per-view correlations
    K = torch.tensor([[[5.0, 0, 3], [0, 5.0, 2], [0, 0, 1]]])
    T = torch.eye(4)[None]
    from mvs_pipeline.geometry.warping import relative_projection

    rel = relative_projection(K, T, K, T)
    srcs = [torch.rand(B, C, H, W), torch.rand(B, C, H, W)]
    hyp = torch.rand(B, D, H, W) + 1
    cost, atts = aggregate(ref, srcs, [rel, rel], hyp, G, 2.0, return_attention=True)
    for a in atts:
        assert torch.allclose(a.sum(1), torch.ones(B, H, W), atol=1e-6)
    cors = [group_correlation(ref, s[:, :, None].expand(B, C, D, H, W), G) for s in srcs]
    expect = (atts[0][:, None] * cors[0] + atts[1][:, None] * cors[1]) / (atts[0] + atts[1])[:, None]
    assert torch.allclose(cost, expect, atol=1e-5)


def test_fast_path_equals_reference_in_eval():
    fast, ref = model_pair(seed=1)
    images, K, T, dmin, dmax, _ = scene_batch(128, 192, 3)
    with torch.inference_mode():
        a = fast(images, K, T, dmin, dmax)
        b = ref(images, K, T, dmin, dmax)
    same = (a["depth"] == b["depth"]).float().mean().item()
    assert same > 0.999, same
    assert (a["confidence"] - b["confidence"]).abs().max().item() < 1e-4
    for sa, sb in zip(a["stages"], b["stages"], strict=True):
        assert torch.equal(sa["hypotheses"], sb["hypotheses"]) or same < 1.0
    assert fast._fused is not None  # the BN-folded path really ran


def test_fused_cache_follows_weight_changes():
    fast, ref = model_pair(seed=2)
    images, K, T, dmin, dmax, _ = scene_batch(64, 64, 2)
    with torch.inference_mode():
        fast(images, K, T, dmin, dmax)
    with torch.no_grad():
        for m in (fast, ref):
            m.reg[3].prob.weight.mul_(3.0)
            m.feature.conv0[0].bn.running_var.mul_(2.0)
    with torch.inference_mode():
        a = fast(images, K, T, dmin, dmax)["stages"][0]["probabilities"]
        b = ref(images, K, T, dmin, dmax)["stages"][0]["probabilities"]
    assert (a - b).abs().max() < 1e-5


def test_folded_training_path_equals_reference_and_trains_bn():
    fast, ref = model_pair(seed=3)
    fast.train()
    ref.train()
    images, K, T, dmin, dmax, _ = scene_batch(64, 128, 3)
    a = fast(images, K, T, dmin, dmax)
    b = ref(images, K, T, dmin, dmax)
    for sa, sb in zip(a["stages"], b["stages"], strict=True):
        assert (sa["probabilities"] - sb["probabilities"]).abs().max() < 1e-4
    for (ka, va), (kb, vb) in zip(fast.state_dict().items(), ref.state_dict().items(), strict=True):
        assert ka == kb
        assert torch.allclose(va.float(), vb.float(), atol=1e-5), ka  # running stats updated alike


def test_reg_folded_gradcheck():
    torch.manual_seed(0)
    reg = Reg2D(1, base=2).double()
    randomise_batchnorm(reg)
    reg.eval()
    D = 3
    x = torch.rand(1, 1, D, 8, 8, dtype=torch.float64, requires_grad=True)

    def folded(inp):
        return reg.forward_folded(inp.transpose(1, 2).reshape(D, 1, 8, 8), D)

    assert torch.allclose(folded(x), reg(x), atol=1e-10)
    assert torch.autograd.gradcheck(folded, (x,), eps=1e-6, atol=1e-5, fast_mode=True)


def test_loss_gradient_end_to_end_is_finite():
    from mvs_pipeline.models.loss import mvster_loss

    torch.manual_seed(0)
    model = MVSTER(mono=True, ndepths=(4, 4, 2, 2)).train()
    images, K, T, dmin, dmax, depth = scene_batch(64, 128, 2)
    out = model(images, K, T, dmin, dmax)
    assert all("mono_depth" in st for st in out["stages"][1:])
    total, terms = mvster_loss(out, depth, depth > 0, mono_weight=3e-4)
    assert math.isfinite(total.item()) and total.item() > 0
    total.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert len(grads) == len(list(model.parameters()))
    assert all(torch.isfinite(g).all() for g in grads)
    assert model.reg[3].prob.weight.grad.abs().sum() > 0
    assert model.feature.conv0[0].conv.weight.grad.abs().sum() > 0
    assert model.mono_depth_decoder.conv3x3[2].weight.grad.abs().sum() > 0
    assert terms["mono"] > 0


def test_mono_branch_is_training_only():
    model = MVSTER(mono=True).eval()
    images, K, T, dmin, dmax, _ = scene_batch(64, 64, 2)
    with torch.inference_mode():
        out = model(images, K, T, dmin, dmax)
    assert all("mono_depth" not in st for st in out["stages"])


def test_up2_conv3x3_equals_conv_of_upsampled():
    import torch.nn.functional as F

    from mvs_pipeline.models.feature import up2_conv3x3, up2_conv3x3_weights

    torch.manual_seed(0)
    x = torch.rand(2, 16, 5, 7)
    w = torch.randn(4, 16, 3, 3)
    expect = F.conv2d(F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True), w, padding=1)
    got = up2_conv3x3(x, *up2_conv3x3_weights(w))
    assert got.shape == expect.shape
    assert torch.allclose(got, expect, atol=1e-5)


def test_range_guide_keeps_the_later_stages_on_the_surface():
    """With the GT as range guide every stage's range brackets the GT (a random model alone misses it);
    the guide changes which bin is subdivided, not what the stages predict from their inputs."""
    from mvs_pipeline.models.loss import mvster_loss

    torch.manual_seed(0)
    model = MVSTER().train()
    images, K, T, dmin, dmax, depth = scene_batch(128, 192, 3)
    mask = depth > 0
    with torch.no_grad():
        free = model(images, K, T, dmin, dmax)
        guided = model(images, K, T, dmin, dmax, range_guide=torch.where(mask, depth, 0))
    _, t_free = mvster_loss(free, depth, mask)
    _, t_guided = mvster_loss(guided, depth, mask)
    assert t_guided["out_of_range"] < 0.02 < 0.2 < t_free["out_of_range"]
    assert torch.equal(free["stages"][0]["probabilities"], guided["stages"][0]["probabilities"])
    assert not torch.equal(free["stages"][1]["hypotheses"], guided["stages"][1]["hypotheses"])


def test_truncated_training_cascade():
    from mvs_pipeline.models.loss import mvster_loss

    torch.manual_seed(0)
    model = MVSTER().train()
    images, K, T, dmin, dmax, depth = scene_batch(64, 128, 2)
    out = model(images, K, T, dmin, dmax, num_stages=2)
    assert len(out["stages"]) == 2 and out["stages"][1]["depth"].shape[-2:] == (16, 32)
    assert out["depth"].shape == (1, 64, 128) and out["confidence"].shape == (1, 64, 128)
    total, terms = mvster_loss(out, depth, depth > 0)
    total.backward()
    assert "stage3" not in terms and model.feature.conv0[0].conv.weight.grad.abs().sum() > 0
    assert model.reg[2].prob.weight.grad is None  # stages 3-4 untouched
    with pytest.raises(ValueError, match="curriculum"), torch.no_grad():
        model.eval()(images, K, T, dmin, dmax, num_stages=2)


@pytest.mark.parametrize("threads,chunk", [(1, 1 << 22), (4, 1), (3, 2000)])
def test_inference_aggregation_equals_the_straight_one(monkeypatch, threads, chunk):
    """The in-place inference aggregation (hypothesis chunks, row bands for threads at batch 1)
    computes what the straight autograd-friendly one does."""
    from mvs_pipeline.geometry.warping import relative_projection
    from mvs_pipeline.models import aggregation

    torch.manual_seed(0)
    B, C, G, D, H, W = 1, 8, 4, 5, 12, 10
    K = torch.tensor([[[9.0, 0, 4.5], [0, 9.0, 6], [0, 0, 1]]])
    T2 = torch.eye(4)[None].clone()
    T2[0, 0, 3] = 0.3
    rel = [relative_projection(K, T2, K, torch.eye(4)[None]), relative_projection(K, T2 * 0.9, K, torch.eye(4)[None])]
    ref = torch.rand(B, C, H, W)
    srcs = [torch.rand(B, C, H, W) for _ in rel]
    hyp = torch.rand(B, D, H, W) * 3 + 2
    expect = aggregate(ref, srcs, rel, hyp, G, 2.0, straight=True)
    monkeypatch.setattr(aggregation, "_CHUNK_ELEMENTS", chunk)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with torch.no_grad():
            got = aggregate(ref, srcs, rel, hyp, G, 2.0)
    finally:
        torch.set_num_threads(before)
    assert torch.allclose(got, expect, atol=1e-6), (got - expect).abs().max()

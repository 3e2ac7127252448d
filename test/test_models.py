"""Model interface, registry, LEAStereo structure, checkpoints."""
from __future__ import annotations

import pickle

import pytest
import torch
import torch.nn.functional as F

from cot_stereo_ros.models import (CheckpointError, StereoModel, available_backbones, build_model,
                                   default_checkpoint_path, load_checkpoint, save_checkpoint)
from cot_stereo_ros.models.checkpoint import read_checkpoint


SMALL = {"fast": {"max_disp": 32}, "leastereo": {"max_disp": 24}}


def small(name: str, **kw) -> StereoModel:
    torch.manual_seed(0)
    return build_model(name, **{**SMALL[name], **kw})


def pair(b=1, h=37, w=61, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, h, w, generator=g), torch.rand(b, 3, h, w, generator=g)


# -- registry --------------------------------------------------------------------------------

def test_registry_lists_both_backbones_and_rejects_unknown():
    assert {"fast", "leastereo"} <= set(available_backbones())
    with pytest.raises(ValueError, match="unknown backbone 'nope'.*fast.*leastereo"):
        build_model("nope")
    with pytest.raises(ValueError, match="unknown config key"):
        build_model("fast", channelz=3)
    with pytest.raises(ValueError, match="max_disp"):
        build_model("fast", max_disp=30)


def test_fast_default_config_comes_from_models_yaml():
    from cot_stereo_ros.config import config_path, load_yaml

    shipped = load_yaml(config_path("models.yaml"))["fast"]
    m = build_model("fast")
    assert m.max_disp == shipped["max_disp"] >= 192
    for key, value in shipped.items():
        assert m.config[key] == value
    assert m.num_parameters() < 2_000_000  # ships as a few-MB file


# -- the StereoModel contract, for every backbone ----------------------------------------------

@pytest.mark.parametrize("name", ["fast", "leastereo"])
@pytest.mark.parametrize("hw", [(37, 61), (24, 48), (1, 5)])
def test_shapes_dtypes_any_size(name, hw):
    m = small(name).eval()
    left, right = pair(2, *hw)
    with torch.no_grad():
        d = m(left, right)
    assert d.shape == (2, 1, *hw) and d.dtype == torch.float32
    assert torch.isfinite(d).all() and float(d.min()) >= 0 and float(d.max()) <= m.max_disp


@pytest.mark.parametrize("name", ["fast", "leastereo"])
def test_padding_crops_back_exactly(name):
    """Running on an odd size equals running on the replicate-padded input and cropping."""
    m = small(name).eval()
    left, right = pair(1, 29, 53)
    hp, wp = m.padded_size(29, 53)
    assert hp % m.size_divisor == 0 and wp % m.size_divisor == 0 and (hp, wp) != (29, 53)
    pad = lambda x: F.pad(x, (0, wp - 53, 0, hp - 29), mode="replicate")  # noqa: E731
    with torch.no_grad():
        d = m(left, right)
        d_full = m(pad(left), pad(right))
    assert torch.allclose(d, d_full[..., :29, :53], atol=1e-5)


class _Coords(StereoModel):
    """The prediction is the x coordinate: the crop must keep the top-left corner."""

    size_divisor = 16

    def __init__(self):
        super().__init__({}, 8)

    def predict(self, left, right, all_stages=False):
        w = left.shape[-1]
        return torch.arange(w, dtype=left.dtype).view(1, 1, 1, w).expand(left.shape[0], 1, left.shape[2], w)


def test_crop_keeps_pixel_coordinates():
    d = _Coords()(*pair(1, 7, 19))
    assert d.shape == (1, 1, 7, 19)
    assert torch.equal(d[0, 0, 3], torch.arange(19, dtype=torch.float32))


@pytest.mark.parametrize("name", ["fast", "leastereo"])
def test_eval_mode_is_deterministic(name):
    m = small(name).eval()
    left, right = pair(1, 24, 48, seed=3)
    with torch.no_grad():
        assert torch.equal(m(left, right), m(left, right))


def test_bad_tensor_inputs_raise_value_error():
    m = small("fast")
    with pytest.raises(ValueError, match="differ in shape"):
        m(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 9))
    with pytest.raises(ValueError, match="Bx3xHxW"):
        m(torch.rand(1, 1, 8, 8), torch.rand(1, 1, 8, 8))
    with pytest.raises(ValueError, match="float"):
        m(torch.zeros(1, 3, 8, 8, dtype=torch.uint8), torch.zeros(1, 3, 8, 8, dtype=torch.uint8))
    with pytest.raises(ValueError, match="empty"):
        m(torch.rand(1, 3, 0, 8), torch.rand(1, 3, 0, 8))


# -- LEAStereo ----------------------------------------------------------------------------------

def test_leastereo_parameter_count_matches_published():
    used = build_model("leastereo").num_parameters()
    every = build_model("leastereo", build_unused_heads=True).num_parameters()
    assert every == pytest.approx(1_809_778, rel=0.01)
    assert used == pytest.approx(1_727_024, rel=0.01)


def test_leastereo_forward_backward_smallest_legal_size():
    torch.manual_seed(0)
    m = build_model("leastereo")  # the real network, max_disp 192
    m.train()
    left, right = pair(1, 24, 48)  # H, W: the smallest multiples of 24 with W > H
    d = m(left, right)
    assert d.shape == (1, 1, 24, 48)
    d.mean().backward()
    grads = [p.grad for p in m.parameters()]
    assert all(g is not None for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


# -- checkpoints ----------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["fast", "leastereo"])
def test_checkpoint_roundtrip(tmp_path, name):
    m = small(name).eval()
    path = save_checkpoint(tmp_path / "a" / "m.pt", m, provenance={"data": "bag.mcap", "steps": 12},
                           extra={"step": 12, "opt": {"lr": 1e-4}})
    m2, meta = load_checkpoint(path)
    assert type(m2) is type(m) and m2.config == m.config and not m2.training
    assert meta["backbone"] == name and meta["config"]["max_disp"] == m.max_disp
    prov = meta["provenance"]
    assert prov["data"] == "bag.mcap" and prov["steps"] == 12 and prov["git_rev"] and prov["date"]
    assert meta["normalisation"]["mean"] == pytest.approx(m.mean.flatten().tolist())
    assert meta["extra"]["step"] == 12
    left, right = pair(1, 24, 48)
    with torch.no_grad():
        assert torch.equal(m(left, right), m2(left, right))
    assert read_checkpoint(path)["extra"]["opt"]["lr"] == 1e-4
    assert not list(path.parent.glob(".*tmp"))  # written atomically, no temp left behind


def test_checkpoint_errors_name_file_and_problem(tmp_path):
    m = small("fast")
    good = save_checkpoint(tmp_path / "good.pt", m)
    cases = {}
    cases["missing"] = (tmp_path / "nope.pt", "no such checkpoint")
    (tmp_path / "text.pt").write_text("hello, not a checkpoint")
    cases["text"] = (tmp_path / "text.pt", "not a readable checkpoint")
    (tmp_path / "trunc.pt").write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    cases["truncated"] = (tmp_path / "trunc.pt", "truncated")
    torch.save(m.state_dict(), tmp_path / "bare.pt")
    cases["bare state_dict"] = (tmp_path / "bare.pt", "not a cot_stereo_ros checkpoint")
    (tmp_path / "pickle.pt").write_bytes(pickle.dumps({"format": "x"}))
    cases["foreign pickle"] = (tmp_path / "pickle.pt", "not a")
    data = torch.load(good, weights_only=True)
    torch.save({**data, "backbone": "resnet"}, tmp_path / "unk.pt")
    cases["unknown backbone"] = (tmp_path / "unk.pt", "unknown backbone 'resnet'")
    doubled = 2 * data["config"]["refine_channels"]
    torch.save({**data, "config": {**data["config"], "refine_channels": doubled}}, tmp_path / "mism.pt")
    cases["mismatched"] = (tmp_path / "mism.pt", "do not match")
    torch.save({**data, "version": 99}, tmp_path / "future.pt")
    cases["future version"] = (tmp_path / "future.pt", "version")
    torch.save({**data, "config": {**data["config"], "bogus": 1}}, tmp_path / "badcfg.pt")
    cases["bad config"] = (tmp_path / "badcfg.pt", "cannot rebuild")
    cases["directory"] = (tmp_path, "not a file")
    for what, (path, needle) in cases.items():
        with pytest.raises(CheckpointError) as info:
            load_checkpoint(path)
        msg = str(info.value)
        assert str(path) in msg and needle in msg, (what, msg)
        assert isinstance(info.value, ValueError)


def test_default_checkpoint_path_missing_is_clear():
    try:
        p = default_checkpoint_path()
    except CheckpointError as exc:
        assert "no shipped weights" in str(exc) and "default.pt" in str(exc)
    else:
        assert p.name == "default.pt" and p.is_file()


# -- wiring: supervised training on textured random-shift pairs ------------------------------------

def _texture(b, h, w, g):
    t = torch.zeros(b, 3, h, w)
    for s in (2, 4, 8, 16):
        t += F.interpolate(torch.rand(b, 3, h // s + 1, w // s + 1, generator=g), size=(h, w),
                           mode="bilinear", align_corners=False) / s
    lo, hi = t.amin((1, 2, 3), keepdim=True), t.amax((1, 2, 3), keepdim=True)
    return (t - lo) / (hi - lo)


def _shift_batch(b, h, w, max_shift, g):
    """left(x) = right(x - d), a random constant d per pair; valid where x >= d."""
    d = torch.randint(1, max_shift + 1, (b,), generator=g)
    tex = _texture(b, h, w + max_shift, g)
    left = torch.stack([tex[i, :, :, max_shift - d[i]: max_shift - d[i] + w] for i in range(b)])
    right = tex[:, :, :, max_shift:max_shift + w]
    valid = (torch.arange(w).view(1, 1, 1, w) >= d.view(b, 1, 1, 1)).expand(b, 1, h, w)
    return left, right, d.float().view(b, 1, 1, 1).expand(b, 1, h, w), valid


@pytest.mark.slow
def test_fast_wiring_reaches_subpixel_epe():
    """LEAStereo's run of the same check is bench/bench_wiring.py --clip 1.0 (about 1,000 steps,
    10+ minutes: too slow for the suite)."""
    torch.manual_seed(0)
    h, w, max_shift = 48, 96, 16
    m = build_model("fast", max_disp=32)
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(1)
    held_out = _shift_batch(8, h, w, max_shift, torch.Generator().manual_seed(99))

    def epe():
        m.eval()
        with torch.no_grad():
            l, r, d, v = held_out
            return float((m(l, r) - d).abs()[v].mean())

    before = epe()
    for _ in range(120):
        m.train()
        l, r, d, v = _shift_batch(4, h, w, max_shift, g)
        loss = sum(F.smooth_l1_loss(p[v], d[v]) for p in m(l, r, all_stages=True))
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = epe()
    assert after < 1.0 and after < before / 3, (before, after)


# -- layers and the fast backbone's stages ------------------------------------------------------

def test_groupwise_correlation_matches_the_definition():
    from cot_stereo_ros.models.layers import groupwise_correlation

    g = torch.Generator().manual_seed(0)
    b, c, h, w, levels, groups = 2, 12, 3, 9, 5, 3
    fl, fr = torch.randn(b, c, h, w, generator=g), torch.randn(b, c, h, w, generator=g)
    vol = groupwise_correlation(fl.contiguous(memory_format=torch.channels_last), fr, levels, groups)
    assert vol.shape == (b * levels, groups, h, w)
    for d in range(levels):
        for k in range(groups):
            ch = list(range(k, c, groups))  # interleaved groups
            want = torch.zeros(b, h, w)
            want[..., d:] = (fl[:, ch, :, d:] * fr[:, ch, :, : w - d]).sum(1)
            assert torch.allclose(vol.view(b, levels, groups, h, w)[:, d, k], want, atol=1e-5)


def test_context_stage_starts_as_the_identity():
    with_ctx, without = small("fast", context_dilations=[1, 2]), small("fast", context_dilations=[])
    missing = with_ctx.load_state_dict(without.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("ctx_") for k in missing)
    left, right = pair(1, 40, 96)
    with torch.no_grad():
        assert torch.allclose(with_ctx.eval()(left, right), without.eval()(left, right), atol=1e-5)
    with_ctx.train()
    with_ctx(left, right).mean().backward()  # the zero output conv still receives a gradient
    assert with_ctx.ctx_out.weight.grad.abs().sum() > 0


def test_grown_checkpoint_adds_the_volume_context_as_the_identity(tmp_path):
    from cot_stereo_ros.models.checkpoint import grown_model

    base = small("fast").eval()
    path = save_checkpoint(tmp_path / "base.pt", base)
    grown = grown_model(path, volume_context_channels=8, volume_context_dilations=[1, 2]).eval()
    assert grown.volume_context and not base.volume_context
    assert sum(p.numel() for p in grown.parameters()) > sum(p.numel() for p in base.parameters())
    left, right = pair(1, 40, 96)
    with torch.no_grad():
        assert torch.equal(grown(left, right), base(left, right))
    grown.train()
    grown(left, right).mean().backward()  # the zero output conv receives a gradient: it can learn
    assert grown.vctx_out.weight.grad.abs().sum() > 0
    with pytest.raises(CheckpointError, match="does not only add modules"):
        grown_model(path, channels=[16, 24])  # changes the shape of saved weights


def test_grown_checkpoint_adds_feature_branches_as_the_identity(tmp_path):
    from cot_stereo_ros.models.checkpoint import grown_model
    from cot_stereo_ros.models.widen import widened

    base = small("fast").eval()
    path = save_checkpoint(tmp_path / "base.pt", base)
    grown = grown_model(path, feature_dilations=[2, 4]).eval()
    assert len(grown.f8) == len(base.f8) + 2 and grown.config["feature_dilations"] == [2, 4]
    left, right = pair(1, 40, 96)
    with torch.no_grad():
        assert torch.equal(grown(left, right), base(left, right))
    grown.train()
    grown(left, right).mean().backward()  # the zero second conv receives a gradient: it can learn
    assert grown.f8[-1].c2.weight.grad.abs().sum() > 0
    with torch.no_grad():  # once trained (non-zero), the branches change the output
        for branch in grown.f8[-2:]:
            branch.c2.weight.normal_(0, 0.1)
        grown.eval()
        changed = grown(left, right)
        assert not torch.allclose(changed, base(left, right))
        wide = widened(grown, 2, seed=1).eval()  # widening covers the branches
        assert (wide(left, right) - changed).abs().max() < 0.02


def test_widened_network_computes_what_the_trained_one_does():
    from cot_stereo_ros.models.widen import widened

    base, _ = load_checkpoint(default_checkpoint_path())
    wide = widened(base, 2, seed=3).eval()
    assert wide.config["channels"] == [2 * c for c in base.config["channels"]]
    assert wide.config["refine_channels"] == 2 * base.config["refine_channels"]
    assert sum(p.numel() for p in wide.parameters()) > 3 * sum(p.numel() for p in base.parameters())
    g = torch.Generator().manual_seed(0)
    left = torch.rand(1, 3, 64, 160, generator=g)
    right = torch.roll(left, -6, 3) + 0.05 * torch.rand(1, 3, 64, 160, generator=g)
    with torch.no_grad():
        a, b = base(left, right), wide(left, right)
    assert a.std() > 0.5  # a real estimate, not a constant
    assert (a - b).abs().max() < 0.02 and (a - b).abs().mean() < 2e-3  # float rounding only
    wide.train()
    wide(left, right).mean().backward()  # the copies of a channel learn differently from step 0
    grad = wide.ref_blocks[0].c1.weight.grad
    half = grad.shape[0] // 2
    assert not torch.allclose(grad[:half], grad[half:])


def test_widening_refuses_other_backbones_and_bad_factors():
    from cot_stereo_ros.models.widen import widened

    with pytest.raises(ValueError, match="fast backbone"):
        widened(small("leastereo"), 2)
    with pytest.raises(ValueError, match="whole number"):
        widened(small("fast"), 1.5)


def test_checkpoint_missing_a_later_option_rebuilds_the_old_network(tmp_path):
    """A checkpoint written before the context stage existed has no ``context_dilations`` key:
    it must rebuild without that stage (constructor default), not with models.yaml's."""
    old = small("fast", context_dilations=[]).eval()
    data = read_checkpoint(save_checkpoint(tmp_path / "old.pt", old))
    for key in ("context_channels", "context_dilations"):
        del data["config"][key]
    torch.save(data, tmp_path / "legacy.pt")
    m, _ = load_checkpoint(tmp_path / "legacy.pt")
    assert not m.context
    left, right = pair(1, 24, 48)
    with torch.no_grad():
        assert torch.equal(m(left, right), old(left, right))


def test_soft_argmin_stays_float32_under_autocast():
    from cot_stereo_ros.models.layers import soft_argmin

    logits = torch.randn(1, 24, 5, 7) * 4
    ref, _ = soft_argmin(logits, confidence=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        d, conf = soft_argmin(logits.bfloat16(), confidence=True)
    assert d.dtype == torch.float32 and conf.dtype == torch.float32
    # the bf16 logits carry 8 significant bits; the expectation itself is not rounded to bf16
    # (which would snap values in 16-24 to steps of 0.125)
    assert (d - ref).abs().max() < 0.1
    assert not torch.equal(d, d.bfloat16().float())


# -- weight averaging (models.soup) ------------------------------------------------------------

def _perturbed(base: StereoModel, seed: int) -> StereoModel:
    g = torch.Generator().manual_seed(seed)
    model = build_model("fast", **SMALL["fast"])
    model.load_state_dict({k: v + 0.01 * torch.randn(v.shape, generator=g) if v.is_floating_point() else v
                           for k, v in base.state_dict().items()})
    return model


def test_soup_is_the_weighted_mean_and_a_loadable_checkpoint(tmp_path):
    from cot_stereo_ros.models.soup import main, soup_checkpoint
    base = small("fast")
    a, b = _perturbed(base, 1), _perturbed(base, 2)
    pa, pb = save_checkpoint(tmp_path / "a.pt", a), save_checkpoint(tmp_path / "b.pt", b)
    out = soup_checkpoint([pa, pb], tmp_path / "ab.pt", weights=[1, 3])
    model, meta = load_checkpoint(out)
    sa, sb = a.state_dict(), b.state_dict()
    for k, v in model.state_dict().items():
        want = 0.25 * sa[k] + 0.75 * sb[k] if v.is_floating_point() else sa[k]
        assert torch.allclose(v, want, atol=1e-7), k
    assert [s["weight"] for s in meta["provenance"]["soup"]] == [1.0, 3.0]
    assert main([str(tmp_path / "same.pt"), str(pa), str(pa), "--note", "two copies"]) == 0
    same, meta = load_checkpoint(tmp_path / "same.pt")
    left, right = pair()
    with torch.no_grad():
        assert torch.allclose(same(left, right), a.eval()(left, right), atol=1e-5)
    assert meta["provenance"]["note"] == "two copies"


def test_soup_refuses_other_architectures_and_bad_weights(tmp_path, capsys):
    from cot_stereo_ros.models.soup import main, soup_checkpoint
    pa = save_checkpoint(tmp_path / "a.pt", small("fast"))
    pw = save_checkpoint(tmp_path / "wide.pt", small("fast", channels=[16, 24]))
    pl = save_checkpoint(tmp_path / "l.pt", small("leastereo"))
    with pytest.raises(CheckpointError, match="wide.pt: weight .* has shape"):
        soup_checkpoint([pa, pw], tmp_path / "x.pt")
    with pytest.raises(CheckpointError, match="cannot average backbones"):
        soup_checkpoint([pa, pl], tmp_path / "x.pt")
    with pytest.raises(CheckpointError, match="1 weight.* for 2 checkpoint"):
        soup_checkpoint([pa, pa], tmp_path / "x.pt", weights=[1])
    with pytest.raises(CheckpointError, match="positive sum"):
        soup_checkpoint([pa, pa], tmp_path / "x.pt", weights=[0, 0])
    assert main([str(tmp_path / "x.pt"), str(pa), str(tmp_path / "missing.pt")]) == 2
    assert "missing.pt: no such checkpoint file" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


def test_fast_matches_over_a_wider_range_without_new_weights():
    """``disparity_range``: the same weights over more levels (the upsampled inference's range);
    at its own range the output is unchanged to the bit, and the range is restored on exit."""
    torch.manual_seed(0)
    net = small("fast", max_disp=32).eval()
    l, r = pair(h=32, w=96)
    with torch.no_grad():
        base = net(l, r)
        with net.disparity_range(32):
            same = net(l, r)
        with net.disparity_range(64):
            assert net.match_levels == 8
            wide = net(l, r)
    assert torch.equal(base, same) and net.match_levels == net.levels == 4
    assert wide.shape == base.shape and torch.isfinite(wide).all() and not torch.equal(wide, base)
    with pytest.raises(RuntimeError):
        with net.disparity_range(48):
            raise RuntimeError("inside")
    assert net.match_levels == 4
    for bad in (30, 8, 64.0, True):
        with pytest.raises(ValueError, match="multiple of 8"):
            with net.disparity_range(bad):
                pass
    vctx = small("fast", max_disp=32, volume_context_channels=8).eval()
    with pytest.raises(ValueError, match="volume-aware context"):
        with vctx.disparity_range(64):
            pass
    lea = small("leastereo")
    with pytest.raises(ValueError, match="trained range"):
        with lea.disparity_range(2 * lea.max_disp):
            pass

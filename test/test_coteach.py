"""The co-teaching step (Algorithm 1), its switches and the R(T) / lr schedules."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from cot_stereo_ros.training import coteach, schedule
from cot_stereo_ros.training.augment import AugmentConfig


class LayeredPairs(Dataset):
    """Tiny exact stereo pairs: a textured background and a textured box in front of it.

    Integer disparities (background 2-4 px, box 7-10 px), so left, right, disparity and the true
    occlusion (background the box hides in the right view, or out of view) are exact.
    """

    def __init__(self, n: int, h: int = 32, w: int = 64, seed: int = 0) -> None:
        self.n, self.h, self.w, self.seed = n, h, w, seed

    def __len__(self) -> int:
        return self.n

    def _texture(self, rng, h, w) -> np.ndarray:
        coarse = torch.from_numpy(rng.random((1, 3, h // 3 + 2, w // 3 + 2), dtype=np.float32))
        return torch.nn.functional.interpolate(coarse, size=(h, w), mode="bicubic", align_corners=True)[0].clamp(0, 1).numpy()

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, i])
        h, w, pad = self.h, self.w, 16
        d_bg, d_fg = int(rng.integers(2, 5)), int(rng.integers(7, 11))
        bg, fg = self._texture(rng, h, w + pad), self._texture(rng, h, w + pad)
        y0, x0 = int(rng.integers(0, h // 2)), int(rng.integers(0, w // 2))
        y1, x1 = y0 + int(rng.integers(h // 4, h // 2)), x0 + int(rng.integers(w // 6, w // 3))
        ys, xs = np.mgrid[0:h, 0:w]
        rows = (ys >= y0) & (ys < y1)
        fg_r = rows & (xs >= x0) & (xs < x1)
        right = np.where(fg_r[None], fg[:, :, pad : pad + w], bg[:, :, pad : pad + w])
        fg_l = rows & (xs - d_fg >= x0) & (xs - d_fg < x1)
        disp = np.where(fg_l, d_fg, d_bg).astype(np.float32)
        u = xs - disp.astype(int) + pad
        left = np.where(fg_l[None], fg[:, ys, u], bg[:, ys, u])
        xr = xs - d_bg
        occ = ~fg_l & ((xr < 0) | (rows & (xr >= x0) & (xr < x1)))
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
        return {"left": t(left).float(), "right": t(right).float(), "disp": t(disp)[None],
                "valid": torch.ones(1, h, w, dtype=torch.bool), "occ": t(occ)[None]}


def batch_of(ds: Dataset, idx) -> dict[str, torch.Tensor]:
    samples = [ds[i] for i in idx]
    return {k: torch.stack([s[k] for s in samples]) for k in samples[0]}


def small_nets(n: int = 2, max_disp: int = 16):
    from cot_stereo_ros.models import build_model

    nets = []
    for i in range(n):
        torch.manual_seed(i)
        nets.append(build_model("fast", max_disp=max_disp))
    return nets


# ----------------------------------------------------------------------------- schedule


def test_dynamic_threshold_at_the_paper_points():
    t_max = 50.0
    t_k = 0.2 * t_max
    assert schedule.occlusion_threshold(0, t_max) == pytest.approx(1.0)
    assert schedule.occlusion_threshold(t_k / 2, t_max) == pytest.approx(1 - 0.7 / 2)
    assert schedule.occlusion_threshold(t_k, t_max) == pytest.approx(0.3)
    assert schedule.occlusion_threshold(t_max, t_max) == pytest.approx(0.3)
    with pytest.raises(schedule.ScheduleError):
        schedule.occlusion_threshold(1, 0)


def test_learning_rate_decays_exponentially_to_the_final_ratio():
    lrs = [schedule.learning_rate(s, 100, 1e-4, 0.1) for s in (0, 50, 100)]
    assert lrs == pytest.approx([1e-4, 1e-4 * 0.1**0.5, 1e-5])
    assert schedule.learning_rate(40, 100) / schedule.learning_rate(30, 100) == pytest.approx(
        schedule.learning_rate(11, 100) / schedule.learning_rate(1, 100))
    with pytest.raises(schedule.ScheduleError):
        schedule.learning_rate(0, 10, final_ratio=0.0)


# ----------------------------------------------------------------------------- the swap


def _loss_a(monkeypatch, nets, batch, cfg, o_a, o_b) -> float:
    """A's loss when the occlusion module returns ``o_a`` for A and ``o_b`` for B."""
    queue = [o_a, o_b]

    def fake(d_left, d_right, method):
        o = queue.pop(0)
        return o, o

    monkeypatch.setattr(coteach, "occlusion_maps", fake)
    terms, _, _ = coteach.coteach_losses(nets, batch, 1.0, cfg, AugmentConfig(), torch.Generator().manual_seed(0))
    return float(terms[0]["loss"].detach())


@pytest.mark.parametrize("swap", [True, False])
def test_swap_decides_whose_occlusion_teaches_a(monkeypatch, swap):
    ds = LayeredPairs(2)
    batch = batch_of(ds, [0, 1])
    nets = small_nets()
    cfg = coteach.CoTeachConfig(swap=swap)
    g = torch.Generator().manual_seed(1)
    base = torch.zeros(2, 1, 32, 64)
    other = (torch.rand(2, 1, 32, 64, generator=g) > 0.5).float()
    ref = _loss_a(monkeypatch, nets, batch, cfg, base, base)
    b_changed = _loss_a(monkeypatch, nets, batch, cfg, base, other)
    a_changed = _loss_a(monkeypatch, nets, batch, cfg, other, base)
    if swap:
        assert b_changed != pytest.approx(ref, rel=1e-4) and a_changed == pytest.approx(ref, rel=1e-6)
    else:
        assert a_changed != pytest.approx(ref, rel=1e-4) and b_changed == pytest.approx(ref, rel=1e-6)


def test_threshold_drops_pixels_above_R():
    o = torch.tensor([0.1, 0.5, 0.9])
    assert torch.equal(coteach.apply_threshold(o, 0.3), torch.tensor([0.1, 1.0, 1.0]))
    assert torch.equal(coteach.apply_threshold(o, 1.0), o)


# ----------------------------------------------------------------------------- the step


def test_outputs_carry_gradient_only_where_they_should():
    ds = LayeredPairs(2)
    batch = batch_of(ds, [0, 1])
    cfg = coteach.CoTeachConfig()
    terms, out, occ = coteach.coteach_losses(small_nets(), batch, 0.5, cfg, AugmentConfig(), torch.Generator().manual_seed(0))
    for o, oc in zip(out, occ):
        assert o.D.requires_grad and o.D_t_star.requires_grad
        assert not (o.O.requires_grad or o.O_t.requires_grad or o.D_t.requires_grad or oc.requires_grad)
        assert o.D.shape == o.O.shape == o.D_t.shape == o.O_t.shape == (2, 1, 32, 64)
        assert 0.0 <= float(o.O.min()) and float(o.O.max()) <= 1.0
    assert all(torch.isfinite(t["loss"]) for t in terms)


@pytest.mark.parametrize("mode,switches", [
    ("coteach", {}),
    ("coteach", {"swap": False, "dynamic_threshold": False}),
    ("coteach", {"smoothness": False, "augmentation": False, "occlusion": "lrcheck"}),
    ("single", {}),
    ("supervised", {}),
])
def test_one_step_updates_every_network(mode, switches):
    ds = LayeredPairs(2)
    batch = batch_of(ds, [0, 1])
    cfg = coteach.CoTeachConfig(mode=mode, **switches)
    nets = small_nets(cfg.num_networks)
    before = [[p.detach().clone() for p in n.parameters()] for n in nets]
    opts = [torch.optim.Adam(n.parameters(), lr=1e-3) for n in nets]
    logs = coteach.coteach_step(nets, opts, batch, 0.3, cfg, AugmentConfig(), torch.Generator().manual_seed(0))
    assert np.isfinite(logs["loss"])
    for n, b in zip(nets, before):
        assert any(not torch.equal(p, q) for p, q in zip(n.parameters(), b))


@pytest.mark.parametrize("bad", [{"mode": "both"}, {"occlusion": "magic"}, {"l1": -1.0}, {"l3": -0.5}, {"swapp": True},
                                 {"photometric": False, "smoothness": False, "augmentation": False}])
def test_bad_switches_are_clear_errors(bad):
    with pytest.raises(coteach.CoTeachError):
        coteach.CoTeachConfig.from_dict(bad)


@pytest.mark.parametrize("cfg, missing", [(coteach.CoTeachConfig(mode="supervised"), "ground-truth"),
                                          (coteach.CoTeachConfig(mode="single", l3=0.1), "prior")])
def test_a_step_without_the_batch_entry_its_mode_needs_is_a_clear_error(cfg, missing):
    ds = LayeredPairs(1)
    batch = {k: v for k, v in batch_of(ds, [0]).items() if k in ("left", "right")}
    net = small_nets(1)[0]
    with pytest.raises(coteach.CoTeachError, match=missing):
        coteach.coteach_step([net], [torch.optim.Adam(net.parameters())], batch, 1.0, cfg, AugmentConfig(),
                             torch.Generator())


def test_supervised_stage_weights_supervise_every_stage():
    ds = LayeredPairs(2)
    batch = batch_of(ds, [0, 1])
    net = small_nets(1)[0]
    opt = torch.optim.SGD(net.parameters(), lr=0.0)  # lr 0: compare losses of the same weights
    from cot_stereo_ros.training import losses

    with torch.no_grad():
        stages = net(batch["left"], batch["right"], all_stages=True)
    per_stage = [float(losses.supervised_loss(s, batch["disp"], batch["valid"])) for s in stages]
    assert len(stages) == 3 and len(set(round(v, 6) for v in per_stage)) > 1
    gen = torch.Generator().manual_seed(0)
    for weights, want in [(None, per_stage[-1]), ([0.0, 0.0, 1.0], per_stage[-1]),
                          ([0.5, 0.7, 1.0], 0.5 * per_stage[0] + 0.7 * per_stage[1] + per_stage[2])]:
        cfg = coteach.CoTeachConfig(mode="supervised", stage_weights=weights)
        logs = coteach.coteach_step([net], [opt], batch, 0.3, cfg, AugmentConfig(), gen)
        assert logs["loss"] == pytest.approx(want, rel=1e-5)


def test_supervised_truth_beyond_the_network_range_is_left_out():
    """Truth at or past max_disp (a zoomed-in sample) adds nothing to the loss: the loss of a batch
    with such pixels equals the loss over the others alone."""
    from cot_stereo_ros.training import losses

    batch = batch_of(LayeredPairs(2), [0, 1])
    net = small_nets(1)[0]
    far = torch.zeros_like(batch["valid"])
    far[..., :, :5] = True
    batch["disp"] = torch.where(far, torch.full_like(batch["disp"], float(net.max_disp) + 3.0), batch["disp"])
    with torch.no_grad():
        want = float(losses.supervised_loss(net(batch["left"], batch["right"]), batch["disp"], batch["valid"] & ~far))
    logs = coteach.coteach_step([net], [torch.optim.SGD(net.parameters(), lr=0.0)], batch, 1.0,
                                coteach.CoTeachConfig(mode="supervised"), AugmentConfig(), torch.Generator())
    assert logs["loss"] == pytest.approx(want, rel=1e-5)

"""The co-teaching step (paper Algorithm 1, lines 4-8) and its ablation switches.

``coteach_step`` is the whole algorithm for one mini-batch; everything else here is a named
piece of one of its lines. Modes:

- ``coteach``: networks A and B; the switches below give the rows of the paper's Table 1.
- ``single``: network A alone, trained on its own occlusion (the no-co-teaching baseline).
- ``supervised``: network A alone, smooth-L1 on ground truth (pretraining on synthetic scenes).

Switches (``CoTeachConfig``): ``swap`` (A's losses use B's O and O~ and vice versa),
``dynamic_threshold`` (``O(O > R(T)) = 1``), ``photometric`` / ``smoothness`` / ``augmentation``
(each of L_ph, L_sm, L_da on or off). Row (a) of Table 1 is ``swap=False, dynamic_threshold=False``,
(d) ``smoothness=False, augmentation=False``, (g) everything on (the default).

Choices where the paper is silent (see README "Training"):

- One batched forward per network per step: ``[I_l ; flip(I_r) ; I~_l]`` against
  ``[I_r ; flip(I_l) ; I~_r]``. Its first part is D (with gradient), the second the right-view
  disparity D_R by the flipped/swapped pair (detached: it only feeds O and the flip augmentation),
  the third D~* (with gradient). One forward keeps DistributedDataParallel to one reduction.
- O~ is computed on line 4, before the threshold of line 5, as ``T_occ(1 - O)`` times the validity
  of the transformed target; the augmentation parameters are shared by A and B in a step, so the
  peer's O~ lives in the same augmented frame as one's own D~.
- Occlusion maps always come from ``cot_stereo_ros.occlusion`` under no-grad.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Mapping, Sequence

import torch

from . import augment, losses

MODES = ("coteach", "single", "supervised")


class CoTeachError(ValueError):
    """A co-teaching setting that cannot be used."""


@dataclass
class CoTeachConfig:
    mode: str = "coteach"
    swap: bool = True
    dynamic_threshold: bool = True
    photometric: bool = True
    smoothness: bool = True
    augmentation: bool = True
    l1: float = 0.1  # smoothness weight (README "Training" says how it was picked)
    l2: float = 0.01  # data-augmentation weight
    l3: float = 0.0  # occluded-pixel prior weight (not in the paper; needs batch["prior"]); 0: off
    proxy: float = 0.0  # weight of smooth-L1 on confident SGBM matches (not in the paper; batch["proxy"]); 0: off
    alpha: float = 0.85
    smooth_normalize: bool = True
    smooth_order: int = 1  # 1: the paper's first-order L_sm; 2: second-order (zero on planes)
    mask_out_of_view: bool = True
    occlusion: str = "range"  # or "lrcheck" | "union" (cot_stereo_ros.occlusion.METHODS)
    grad_clip: float | None = 1.0
    stage_weights: list[float] | None = None  # supervised: weight of each stage, coarse to fine (None: final only)

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any] | None) -> "CoTeachConfig":
        cfg = dict(cfg or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise CoTeachError(f"unknown co-teaching key(s) {unknown} (known: {sorted(known)})")
        out = cls(**cfg)
        if out.mode not in MODES:
            raise CoTeachError(f"mode must be one of {MODES}, got {out.mode!r}")
        from cot_stereo_ros.choices import OCCLUSION_METHODS

        if out.occlusion not in OCCLUSION_METHODS:
            raise CoTeachError(f"occlusion must be one of {OCCLUSION_METHODS}, got {out.occlusion!r}")
        if out.mode != "supervised" and not (out.photometric or out.smoothness or out.augmentation or out.proxy > 0):
            raise CoTeachError("at least one of photometric, smoothness, augmentation, proxy must be on")
        if out.smooth_order not in (1, 2):
            raise CoTeachError(f"smooth_order must be 1 or 2, got {out.smooth_order!r}")
        if min(out.l1, out.l2, out.l3, out.proxy) < 0 or not 0.0 <= out.alpha <= 1.0:
            raise CoTeachError(f"need l1, l2, l3, proxy >= 0 and alpha in [0, 1], got {out.l1}, {out.l2}, {out.l3}, "
                               f"{out.proxy}, {out.alpha}")
        return out

    @property
    def num_networks(self) -> int:
        return 2 if self.mode == "coteach" else 1

    @property
    def needs_occlusion(self) -> bool:
        """Whether any loss term reads O or O~ (else the right-view pass is skipped)."""
        return self.photometric or self.augmentation or self.l3 > 0


@dataclass
class Outputs:
    """What one network yields for a batch (Algorithm 1, line 4)."""

    D: torch.Tensor  # disparity of (I_l, I_r), with gradient
    O: torch.Tensor  # occlusion probability of the left view (1 = occluded), no gradient
    D_t: torch.Tensor | None  # D~ = T_disp(D): the teacher target, no gradient
    D_t_star: torch.Tensor | None  # D~*: prediction on the augmented pair, with gradient
    O_t: torch.Tensor | None  # O~ = T_occ(1 - O) * valid(D~): the augmentation-loss weight, no gradient


def occlusion_maps(d_left: torch.Tensor, d_right: torch.Tensor, method: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Occlusion of the left view and of the right view (the latter by the mirrored problem)."""
    from cot_stereo_ros import occlusion

    with torch.no_grad():
        o_left = occlusion.estimate_occlusion(d_left, d_right, method)
        o_right = occlusion.estimate_occlusion(d_right.flip(-1), d_left.flip(-1), method).flip(-1)
    return o_left, o_right


def forward_outputs(net, left, right, params: augment.AugmentParams | None, aug_pair, cfg: CoTeachConfig) -> Outputs:
    """Line 4 for one network: D, O, D~, D~* and O~ from a single batched forward."""
    b = left.shape[0]
    if not cfg.needs_occlusion:  # proxy labels (and L_sm) alone: no right view, no occlusion
        D = net(left, right)
        return Outputs(D, torch.zeros_like(D.detach()), None, None, None)
    from cot_stereo_ros.occlusion import split_two_view, two_view_batch

    D, d_right, D_t_star = split_two_view(net(*two_view_batch(left, right, *([aug_pair] if params is not None else []))), b)
    d_right = d_right.detach()
    O_left, O_right = occlusion_maps(D.detach(), d_right, cfg.occlusion)
    if params is None:
        return Outputs(D, O_left, None, None, None)
    with torch.no_grad():
        max_disp = getattr(_unwrap(net), "max_disp", None)
        D_t, valid = augment.transform_disparity(params, D.detach(), d_right, max_disp)
        O_t = augment.transform_mask(params, 1.0 - O_left, 1.0 - O_right) * valid
    return Outputs(D, O_left, D_t, D_t_star, O_t)


def apply_threshold(O: torch.Tensor, R: float) -> torch.Tensor:
    """Line 5: ``O(O > R) = 1``, dropping likely-occluded pixels from the photometric loss."""
    return torch.where(O > R, torch.ones_like(O), O)


def hybrid_loss(left, right, own: Outputs, O: torch.Tensor, O_t: torch.Tensor | None, cfg: CoTeachConfig,
                prior: torch.Tensor | None = None,
                proxy: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """Lines 6-7: ``L_ph(I_l, I_r, D, O) + l1 L_sm(I_l, D) + l2 L_da(D~, D~*, O~)`` (O, O~ maybe the peer's),
    plus ``l3 L_prior(D, prior, O)`` when ``cfg.l3`` > 0 and ``proxy * L_px(D, proxy labels)`` when
    ``cfg.proxy`` > 0 (smooth L1 on the confident classical matches only)."""
    zero = own.D.new_zeros(())
    ph = losses.photometric_loss(left, right, own.D, O, cfg.alpha, cfg.mask_out_of_view) if cfg.photometric else zero
    sm = losses.smoothness_loss(left, own.D, cfg.smooth_normalize, cfg.smooth_order) if cfg.smoothness else zero
    da = losses.augmentation_loss(own.D_t, own.D_t_star, O_t) if cfg.augmentation else zero
    pr = losses.prior_loss(own.D, prior, O) if cfg.l3 > 0 else zero
    px = losses.supervised_loss(own.D, proxy[0], proxy[1]) if cfg.proxy > 0 else zero
    return {"loss": ph + cfg.l1 * sm + cfg.l2 * da + cfg.l3 * pr + cfg.proxy * px,
            "ph": ph, "sm": sm, "da": da, "pr": pr, "px": px}


def coteach_losses(
    nets: Sequence[torch.nn.Module],
    batch: Mapping[str, torch.Tensor],
    R: float,
    cfg: CoTeachConfig,
    aug_cfg: augment.AugmentConfig,
    generator: torch.Generator,
) -> tuple[list[dict[str, torch.Tensor]], list[Outputs], list[torch.Tensor]]:
    """Algorithm 1, lines 4-7: each network's loss terms, its outputs, its thresholded O."""
    left, right = batch["left"], batch["right"]
    prior = batch.get("prior")
    if cfg.l3 > 0 and prior is None:
        raise CoTeachError("coteach.l3 > 0 needs a 'prior' disparity in the batch (the trainer adds it)")
    proxy = (batch["proxy"], batch["proxy_valid"]) if cfg.proxy > 0 and "proxy" in batch else None
    if cfg.proxy > 0 and proxy is None:
        raise CoTeachError("coteach.proxy > 0 needs 'proxy' labels in the batch (the trainer adds them)")
    params = augment.sample(aug_cfg, (left.shape[0], *left.shape[-2:]), generator, left.device) if cfg.augmentation else None
    aug_pair = augment.transform_images(params, left, right) if params is not None else None
    out = [forward_outputs(net, left, right, params, aug_pair, cfg) for net in nets]  # line 4
    occ = [apply_threshold(o.O, R) if cfg.dynamic_threshold else o.O for o in out]  # line 5
    peer = [1, 0] if (cfg.swap and len(nets) == 2) else list(range(len(nets)))  # the swap
    terms = [hybrid_loss(left, right, out[i], occ[peer[i]], out[peer[i]].O_t, cfg, prior, proxy)
             for i in range(len(nets))]  # lines 6-7
    return terms, out, occ


def coteach_step(
    nets: Sequence[torch.nn.Module],
    optimizers: Sequence[torch.optim.Optimizer],
    batch: Mapping[str, torch.Tensor],
    R: float,
    cfg: CoTeachConfig,
    aug_cfg: augment.AugmentConfig,
    generator: torch.Generator,
) -> dict[str, float]:
    """Algorithm 1, lines 4-8, on one mini-batch (both networks updated); returns float logs."""
    if cfg.mode == "supervised":
        return supervised_step(nets[0], optimizers[0], batch, cfg)
    terms, out, occ = coteach_losses(nets, batch, R, cfg, aug_cfg, generator)  # lines 4-7
    _update(nets, optimizers, sum(t["loss"] for t in terms), cfg.grad_clip)  # line 8
    logs = {"R": R}
    for name, t, oc in zip("AB", terms, occ):
        logs.update({f"{k}_{name}": float(v.detach()) for k, v in t.items()})
        logs[f"occ_{name}"] = float((oc >= 1.0).float().mean())  # fraction dropped from L_ph
    logs["loss"] = sum(logs[f"loss_{n}"] for n in "AB"[: len(nets)]) / len(nets)
    return logs


def supervised_step(net, optimizer, batch: Mapping[str, torch.Tensor], cfg: CoTeachConfig) -> dict[str, float]:
    """Smooth-L1 on ground truth ``disp`` (where ``valid``), for pretraining on synthetic data.

    Truth at or beyond the network's ``max_disp`` is left out: the network cannot output it, and a
    zoomed-in sample (``data.zoom``) can carry it.
    """
    if "disp" not in batch:
        raise CoTeachError("supervised mode needs ground-truth 'disp' in every sample")
    gt = batch["disp"]
    valid = batch.get("valid", True) & (gt < _unwrap(net).max_disp)  # NaN compares False: left out too
    if cfg.stage_weights:  # deep supervision: every stage's full-resolution estimate (PSMNet-style)
        preds = net(batch["left"], batch["right"], all_stages=True)  # paired from the final stage back
        loss = sum(w * losses.supervised_loss(p, gt, valid) for w, p in zip(reversed(cfg.stage_weights), reversed(preds)))
    else:
        loss = losses.supervised_loss(net(batch["left"], batch["right"]), gt, valid)
    _update([net], [optimizer], loss, cfg.grad_clip)
    return {"loss": float(loss.detach()), "loss_A": float(loss.detach())}


def _update(nets, optimizers, loss: torch.Tensor, grad_clip: float | None) -> None:
    for opt in optimizers:
        opt.zero_grad(set_to_none=True)
    loss.backward()
    for net, opt in zip(nets, optimizers):
        if grad_clip:
            torch.nn.utils.clip_grad_norm_(net.parameters(), grad_clip)
        opt.step()


def _unwrap(net: torch.nn.Module) -> torch.nn.Module:
    """The model inside a DistributedDataParallel wrapper (or the model itself)."""
    return getattr(net, "module", net)

"""The report of an offline adaptation (:class:`.offline.Adaptation`): what a user reads after
``train_from_bag``.

Files, each written atomically into the output folder: ``report.json`` (every figure),
``report.md`` (the same for people), ``loss_curve.png`` (the training losses) and
``before_after.png`` (disparity and left-right failures of a few held-out pairs, before/after).
"""
from __future__ import annotations

import io
import json
import logging
from typing import Any, Sequence

import numpy as np

from cot_stereo_ros.adaptation.offline import Adaptation, fmt_time
from cot_stereo_ros.fileio import atomic_write

log = logging.getLogger(__name__)


def write_report(a: Adaptation) -> dict[str, Any]:
    """Write the four files of the report into ``a.out``; returns the JSON report."""
    with atomic_write(a.out / "loss_curve.png") as f:
        f.write(loss_curve_png(a.result.history))
    if a.before is not None and a.after is not None:
        with atomic_write(a.out / "before_after.png") as f:
            f.write(before_after_png(a.pairs, a.eval_idx, a.before, a.after))
    report = report_dict(a)
    with atomic_write(a.out / "report.json", "w") as f:
        json.dump(report, f, indent=2)
    with atomic_write(a.out / "report.md", "w") as f:
        f.write(report_markdown(report))
    return report


def log_summary(a: Adaptation) -> None:
    """The closing lines on the console: the check's figures and where everything went."""
    if a.before and a.after:
        log.info(f"held-out pixels failing the left-right check: {a.before.lr_failures:.3f} before -> "
                 f"{a.after.lr_failures:.3f} after")
        log.info(f"held-out photometric error (mean |L - warp(R, d)|, grey levels, {len(a.eval_idx)} pairs): "
                 f"{a.before.l1_in_view:.2f} before -> {a.after.l1_in_view:.2f} after")
        if a.before.proxy_d1 is not None and a.after.proxy_d1 is not None:
            log.info(f"held-out D1 against SGBM's confident matches: {a.before.proxy_d1:.2f} % before -> "
                     f"{a.after.proxy_d1:.2f} % after")
    r, t = a.result, a.times
    why = ", interrupted" if r.interrupted else (", time budget reached" if r.step < r.total_steps else "")
    log.info(f"wrote {a.checkpoint} ({r.step} of {r.total_steps} steps{why}), report {a.out / 'report.md'}; "
             f"took {fmt_time(t['total'])} (extraction {fmt_time(t['extract'])}, training {fmt_time(t['train'])})")


def report_dict(a: Adaptation) -> dict[str, Any]:
    """Every figure of the run, JSON-ready."""
    info, r = a.pairs.info, a.result
    return {
        "bags": [str(p) for p in a.inputs],
        "topics": info.get("topics"),
        "extraction": info.get("summary"),
        "cache": str(a.pairs.path), "cache_reused": a.cache_reused,
        "pairs": {"total": len(a.pairs), "train": len(a.train_idx), "held_out": len(a.val_idx),
                  "evaluated": len(a.eval_idx)},
        "image_size": info.get("image_size"),
        "init": str(a.init) if a.init else "scratch",
        "steps": r.step, "total_steps": r.total_steps, "interrupted": r.interrupted,
        "resumed": a.resumed,
        "time_s": {k: round(v, 2) for k, v in a.times.items()},
        "before": a.before.as_dict() if a.before else None,
        "after": a.after.as_dict() if a.after else None,
        "checkpoint": str(a.checkpoint),
        "check": {"verdict": a.verdict, "tolerance": a.tolerance, "proxy_tolerance": a.proxy_tolerance,
                  "kept_starting_weights": a.kept_start,
                  "adapted_weights": str(a.candidate)},
        "blend": a.blend, "trained_weights": str(r.checkpoint),
        "loss": [{"step": h["step"], "loss": h["loss"]} for h in r.history if "loss" in h],
    }


def _num(v: float | None) -> str:
    return "no pixel scored" if v is None else f"{v:.3f}"


def report_markdown(r: dict[str, Any]) -> str:
    """``report.md`` from the JSON report."""
    lines = ["# train_from_bag report", "", f"- bags: {', '.join(r['bags'])}"]
    t = r.get("topics") or {}
    lines.append(f"- topics: {t.get('left')} / {t.get('right')} (camera_info {t.get('left_info')} / {t.get('right_info')})")
    p = r["pairs"]
    lines.append(f"- pairs: {p['total']} extracted, {p['train']} for training, {p['held_out']} held out "
                 f"(the end of the drive), image size {r.get('image_size')}")
    why = " (interrupted)" if r["interrupted"] else (" (time budget reached)" if r["steps"] < r["total_steps"] else "")
    lines.append(f"- init: {r['init']}; {r['steps']} of {r['total_steps']} steps{why}")
    ts = r["time_s"]
    lines.append(f"- time: extraction {ts['extract']} s{' (cache reused)' if r['cache_reused'] else ''}, "
                 f"training {ts['train']} s, total {ts['total']} s")
    lines.append(f"- adapted checkpoint: {r['checkpoint']}")
    if r.get("blend") is not None and r["blend"] < 1.0:
        lines.append(f"- blend: the adapted network is {1 - r['blend']:g} x the starting weights + {r['blend']:g} x "
                     f"the trained ones ({r.get('trained_weights')})")
    c = r.get("check") or {}
    if c.get("verdict") == "worse":
        lines.append("- **check: the adapted network is worse on the held-out pairs**; "
                     + ("the output holds the starting weights (the adapted ones: "
                        f"{c['adapted_weights']})" if c.get("kept_starting_weights") else "written anyway (--keep-worse)"))
    elif c.get("verdict"):
        lines.append(f"- check on the held-out pairs: {c['verdict']}")
    lines += ["", "## Extraction", ""] + [f"- {s}" for s in (r.get("extraction") or [])]
    if r.get("before") and r.get("after"):
        b, a = r["before"], r["after"]
        lines += ["", f"## Held-out check ({b['pairs']} pairs)", "",
                  "| | before | after |", "|---|---|---|",
                  f"| mean abs(L - warp(R, d)), in view, grey levels | {_num(b['photometric_l1_in_view'])} | "
                  f"{_num(a['photometric_l1_in_view'])} |",
                  f"| same, pixels passing the left-right check | {_num(b['photometric_l1_non_occluded'])} | "
                  f"{_num(a['photometric_l1_non_occluded'])} |",
                  f"| fraction failing the left-right check | {b['occluded_fraction']:.3f} | {a['occluded_fraction']:.3f} |",
                  *([f"| D1 % against SGBM's confident matches | {b['proxy_d1_percent']:.2f} | "
                     f"{a['proxy_d1_percent']:.2f} |"] if b.get("proxy_d1_percent") is not None
                    and a.get("proxy_d1_percent") is not None else []),
                  "", "![before/after](before_after.png)"]
    lines += ["", "## Loss", "", "![loss](loss_curve.png)", ""]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------- figures
def _png_bytes(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    return buf.getvalue()


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def loss_curve_png(history: list[dict[str, float]]) -> bytes:
    """The training losses per step (network A and B, and A's photometric term where logged)."""
    plt = _pyplot()
    rows = [h for h in history if "loss" in h and "step" in h]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    if rows:
        steps = [r["step"] for r in rows]
        named = [("loss_A", "network A"), ("loss_B", "network B"), ("ph_A", "photometric (A)")]
        plotted = False
        for key, label in named:
            if all(key in r for r in rows):
                ax.plot(steps, [r[key] for r in rows], label=label, alpha=1.0 if key == "loss_A" else 0.6)
                plotted = True
        if not plotted:
            ax.plot(steps, [r["loss"] for r in rows], label="loss")
        if min(r["loss"] for r in rows) > 0:
            ax.set_yscale("log")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no logged steps", ha="center", va="center")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title("co-teaching adaptation")
    ax.grid(alpha=0.3)
    data = _png_bytes(fig)
    plt.close(fig)
    return data


def before_after_png(pairs, indices: Sequence[int], before, after) -> bytes:
    """Left image, disparity and left-right failures before and after, one row per kept pair."""
    plt = _pyplot()
    n = min(len(before.maps), len(after.maps))
    h, w = before.maps[0][0].shape if n else (1, 2)
    panel_w = 3.4
    fig, axes = plt.subplots(max(n, 1), 5, figsize=(5 * panel_w, max(n, 1) * (panel_w * h / w + 0.35) + 0.5),
                             squeeze=False)
    for r in range(n):
        left, _ = pairs.load(indices[r])
        db, ob = before.maps[r]
        da, oa = after.maps[r]
        vmax = float(np.nanpercentile(np.concatenate([db.ravel(), da.ravel()]), 99)) or 1.0
        panels = [(left, None, "left"), (db, "magma", "disparity before"), (da, "magma", "disparity after"),
                  (ob, "gray", "left-right failures before"), (oa, "gray", "left-right failures after")]
        for c, (img, cmap, title) in enumerate(panels):
            ax = axes[r, c]
            if cmap is None:
                ax.imshow(img)
            else:
                ax.imshow(img, cmap=cmap, vmin=0, vmax=vmax if "disparity" in title else 1.0)
            ax.set_title(title, fontsize=9)
            ax.axis("off")
    if n == 0:
        axes[0, 0].text(0.5, 0.5, "no held-out pairs", ha="center", va="center")
    fig.suptitle(f"held-out pairs: photometric L1 {before.l1_in_view:.2f} -> {after.l1_in_view:.2f} grey levels")
    data = _png_bytes(fig)
    plt.close(fig)
    return data

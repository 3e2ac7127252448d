"""Synthetic scene generation speed (pairs per second) and the SGBM/BM baselines on the scenes.

    .venv/bin/python bench/bench_synthetic.py                    # 1242x375, 20 pairs, threads 2 and 1
    .venv/bin/python bench/bench_synthetic.py --pairs 50 --scale 0.5 --domain shifted
    .venv/bin/python bench/bench_synthetic.py --baselines 10     # also score SGBM/BM on 10 scenes
    .venv/bin/python bench/bench_synthetic.py --processes 2      # throughput of 2 worker processes (default)

Prints wall-clock pairs/s and process CPU s/pair per setting (one process with 2 and 1 render
threads, and N worker processes with one thread each, as training's DataLoader workers run it), the per-stage time split of one
thread, and the machine load (other processes on a shared CPU slow every number down).
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def _load() -> str:
    try:
        return "load average %.2f %.2f %.2f" % os.getloadavg()
    except OSError:
        return "load average unknown"


def rate(n: int, seed: int, cfg: dict, domain: str | None) -> dict:
    from cot_stereo_ros.synthetic.scenes import render_pair

    render_pair(seed + 10_000, cfg, domain)  # warm-up: texture bank, atlas, config cache
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(n):
        render_pair(seed + i, cfg, domain)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"pairs_per_s": n / wall, "wall_ms_per_pair": 1000 * wall / n, "cpu_ms_per_pair": 1000 * cpu / n}


def _render_range(args: tuple) -> int:
    from cot_stereo_ros.synthetic.scenes import render_pair

    seeds, cfg, domain = args
    for s in seeds:
        render_pair(s, cfg, domain)
    return len(seeds)


def pool_rate(n: int, seed: int, cfg: dict, domain: str | None, processes: int) -> dict:
    """Steady-state throughput of ``processes`` worker processes (one render thread each) on
    distinct scenes, as SyntheticStereoDataset feeds training through DataLoader workers: each
    worker takes the next scene when it is done (chunks of one), so the rate is not set by the
    slowest worker's last scenes of a short run."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")  # the parent's texture bank and atlas (built by rate()) are inherited
    with ctx.Pool(processes) as pool:
        pool.map(_render_range, [([seed + 20_000 + k], cfg, domain) for k in range(processes)], chunksize=1)  # warm-up
        jobs = [([s], cfg, domain) for s in range(seed, seed + n)]
        t0 = time.perf_counter()
        done = sum(pool.imap_unordered(_render_range, jobs, chunksize=1))
        wall = time.perf_counter() - t0
    return {"pairs_per_s": done / wall, "wall_ms_per_pair": 1000 * wall / done}


def stages(n: int, seed: int, cfg: dict, domain: str | None) -> dict:
    """One-thread time split of the renderer, stage by stage: ms per pair, process CPU time."""
    import math

    import cot_stereo_ros.synthetic.render as R_
    import cot_stereo_ros.synthetic.scenes as S
    from cot_stereo_ros.synthetic.textures import texture_bank

    c = S.synthetic_config(cfg, domain)
    rig = S.make_rig(c)
    bank = texture_bank(int(c["texture_size"]))
    atlas = bank.atlas
    acc: dict[str, float] = {}

    def tick(k: str, t: float) -> float:
        now = time.process_time()
        acc[k] = acc.get(k, 0.0) + now - t
        return now

    for i in range(n):
        t = time.process_time()
        rng = np.random.default_rng([seed + i, 0])
        world, _ = S.build_world(rng, c, rig, bank=bank)
        cams = S._draw_cameras(rng, c)
        R = R_.rotation_cw(0.0, math.radians(0.5), 0.0)
        t = tick("world", t)
        layers = R_._cull(R_._to_camera(world, R.T, np.zeros(3), 0.0), rig.baseline)
        fl, fr = R_._view_forms(layers, 0.0, rig), R_._view_forms(layers, rig.baseline, rig)
        dl, il_ids, bl = R_._zbuffer(layers, fl, 0.0, rig)
        dr, ir_ids, br = R_._zbuffer(layers, fr, rig.baseline, rig)
        t = tick("z-buffer (2 views)", t)
        R_._occlusion(layers, fr, br, dl, rig)
        t = tick("occlusion", t)
        il = R_._shade_view(layers, fl, il_ids, rig, world, R, atlas, float(c["lod_bias"]))
        ir = R_._shade_view(layers, fr, ir_ids, rig, world, R, atlas, float(c["lod_bias"]))
        t = tick("shading (2 views)", t)
        g = np.random.default_rng(i)
        R_.expose(il, cams[0], rig, g, 1.0)
        R_.expose(ir, cams[1], rig, g, 1.0)
        tick("camera model (2 views)", t)
    return {k: 1000 * v / n for k, v in acc.items()} | {"layers": len(layers)}


def baselines(n: int, seed: int, cfg: dict, domain: str | None) -> dict:
    from cot_stereo_ros.baselines import BASELINES
    from cot_stereo_ros.synthetic.scenes import render_pair
    from cot_stereo_ros.metrics import combine, disparity_metrics

    res: dict[str, list] = {k: [] for k in BASELINES}
    for i in range(n):
        s = render_pair(seed + 50_000 + i, cfg, domain)
        for k, fn in BASELINES.items():
            res[k].append(disparity_metrics(fn(s.left, s.right), s.disp_left, occ=s.occ_left))
    keys = ("epe_all", "d1_all", "epe_noc", "d1_noc", "density")
    return {k: {m: round(v, 3) for m, v in combine(r).items() if m in keys} for k, r in res.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pairs", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scale", type=float, default=1.0, help="render_scale (1.0 = 1242x375)")
    p.add_argument("--domain", default=None)
    p.add_argument("--baselines", type=int, default=0, help="score SGBM/BM on this many scenes")
    p.add_argument("--processes", type=int, default=2, help="also measure this many worker processes (0: skip)")
    p.add_argument("--json", help="also write the results here")
    a = p.parse_args()
    out: dict = {"load_before": _load(), "cpus": os.cpu_count(), "render_scale": a.scale, "domain": a.domain or "default"}
    for threads in (2, 1):
        cfg = {"render_scale": a.scale, "threads": threads}
        out[f"threads={threads}"] = {k: round(v, 2) for k, v in rate(a.pairs, a.seed, cfg, a.domain).items()}
    if a.processes:
        cfg = {"render_scale": a.scale, "threads": 1}
        out[f"processes={a.processes}"] = {k: round(v, 2) for k, v in
                                           pool_rate(a.pairs, a.seed, cfg, a.domain, a.processes).items()}
    out["stages_ms_one_thread"] = {k: round(v, 1) for k, v in stages(
        max(3, a.pairs // 4), a.seed, {"render_scale": a.scale}, a.domain).items()}
    if a.baselines:
        out["baselines"] = baselines(a.baselines, a.seed, {"render_scale": a.scale}, a.domain)
    out["load_after"] = _load()
    text = json.dumps(out, indent=1)
    print(text)
    if a.json:
        from cot_stereo_ros.fileio import atomic_write

        with atomic_write(a.json, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()

"""The training loop: learning, exact resume, Ctrl-C, logs, the CLI, and DDP under torchrun (gloo)."""
from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from cot_stereo_ros.config import load_config
from cot_stereo_ros.models.checkpoint import load_checkpoint
from cot_stereo_ros.training import coteach, trainer
from cot_stereo_ros.training.augment import AugmentConfig

sys.path.insert(0, str(Path(__file__).parent))
from test_coteach import LayeredPairs, batch_of  # noqa: E402

TINY = ["model.options={max_disp: 16}", "data.batch_size=4", "data.crop=null", "data.workers=0",
        "optim.lr=1e-3", "log.every=1", "log.progress=false", "log.tensorboard=false", "log.val_at_start=false"]


def tiny_cfg(*extra: str) -> dict:
    return load_config("train.yaml", overrides=[*TINY, *extra])


def _epe(model, ds) -> float:
    b = batch_of(ds, range(len(ds)))
    with torch.no_grad():
        return float((model(b["left"], b["right"]) - b["disp"]).abs().mean())


def _fixed_loss(model, ds) -> float:
    """A's hybrid loss on a fixed batch with a fixed augmentation and R = 1 (nothing dropped)."""
    b = batch_of(ds, range(len(ds)))
    with torch.no_grad():
        terms, _, _ = coteach.coteach_losses([model], b, 1.0, coteach.CoTeachConfig(mode="single"), AugmentConfig(),
                                             torch.Generator().manual_seed(0))
    return float(terms[0]["loss"])


@pytest.mark.slow
def test_short_coteach_run_lowers_loss_and_epe(tmp_path):
    from cot_stereo_ros.models import build_model

    train_set, held_out = LayeredPairs(32, seed=0), LayeredPairs(8, seed=99)
    torch.manual_seed(0)  # network A's initialisation in the trainer (seed 0)
    start = build_model("fast", max_disp=16).eval()
    cfg = tiny_cfg("schedule.steps=20", "log.tensorboard=true", "log.val_at_start=true", "log.val_every=10")
    result = trainer.train(cfg, train_set, held_out, out_dir=tmp_path)
    assert result.step == 20 and not result.interrupted
    trained, meta = load_checkpoint(result.checkpoint)
    assert meta["provenance"]["steps"] == 20 and meta["extra"]["mode"] == "coteach"
    assert _fixed_loss(trained, held_out) < 0.9 * _fixed_loss(start, held_out)  # measured ~0.65 (seeds 0-2)
    assert _epe(trained, held_out) < 0.9 * _epe(start, held_out)  # measured ~0.8
    vals = [h for h in result.history if "val_epe" in h]
    assert [h["step"] for h in vals] == [0, 10, 20] and vals[0]["val_epe"] == pytest.approx(_epe(start, held_out), rel=1e-4)
    assert result.validation == {k: v for k, v in vals[-1].items() if k != "step"} and "val_d1_noc" in vals[-1]
    rows = [r for r in csv.DictReader(open(tmp_path / "metrics.csv")) if r["loss"]]
    assert len(rows) == 20 and {"loss_A", "loss_B", "ph_A", "sm_B", "da_A", "R", "lr", "pairs_per_s"} <= set(rows[0])
    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / "tb").iterdir())


def _weights(path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


@pytest.mark.slow
def test_stopped_run_resumes_with_same_step_threshold_and_lr(tmp_path):
    ds = LayeredPairs(16)
    common = ["schedule.steps=10", "schedule.threshold_unit=step", "schedule.tk_fraction=0.8", "checkpoint.every=3"]
    full = trainer.train(tiny_cfg(*common), ds, out_dir=tmp_path / "full")
    part = trainer.train(tiny_cfg(*common, "budget.steps=5"), ds, out_dir=tmp_path / "part")
    assert part.step == 5
    _, meta = load_checkpoint(part.checkpoint)
    row5 = next(r for r in full.history if r.get("step") == 5)
    assert meta["extra"]["step"] == 5
    with pytest.raises(trainer.TrainError, match="cannot change optim.lr"):
        trainer.train(tiny_cfg(*common, "optim.lr=0.5"), ds, out_dir=tmp_path / "part", resume=True)
    rest = trainer.train(tiny_cfg(*common), ds, out_dir=tmp_path / "part", resume=True)
    assert rest.step == 10
    first = next(r for r in rest.history if r.get("step") == 6)
    ref = next(r for r in full.history if r.get("step") == 6)
    assert first["R"] == ref["R"] and first["lr"] == ref["lr"] and first["loss_A"] == pytest.approx(ref["loss_A"], rel=1e-5)
    assert meta["extra"]["R"] == pytest.approx(first["R"]) and meta["extra"]["lr"] == pytest.approx(first["lr"])
    assert row5["R"] > first["R"]
    a, b = _weights(full.checkpoint), _weights(rest.checkpoint)
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
    assert [int(r["step"]) for r in csv.DictReader(open(tmp_path / "part" / "metrics.csv"))] == list(range(1, 11))


@pytest.mark.slow
def test_weight_average_is_saved_and_resumes(tmp_path):
    ds, d = LayeredPairs(16), 0.5
    plain = [_weights(trainer.train(tiny_cfg("schedule.steps=3", f"budget.steps={k}"), ds, out_dir=tmp_path / f"p{k}").checkpoint)
             for k in (1, 2, 3)]
    ema = trainer.train(tiny_cfg("schedule.steps=3", f"optim.ema={d}"), ds, out_dir=tmp_path / "ema")
    got = _weights(ema.checkpoint)
    for k, v in got.items():  # AveragedModel: the first step copies, then e = d e + (1 - d) w
        want = d * (d * plain[0][k] + (1 - d) * plain[1][k]) + (1 - d) * plain[2][k]
        assert torch.allclose(v, want, atol=1e-6), k
    assert not all(torch.allclose(got[k], plain[2][k]) for k in got)  # the average is not the last weights
    part = trainer.train(tiny_cfg("schedule.steps=3", f"optim.ema={d}", "budget.steps=2", "checkpoint.every=1"), ds,
                         out_dir=tmp_path / "part")
    assert part.step == 2
    rest = trainer.train(tiny_cfg("schedule.steps=3", f"optim.ema={d}"), ds, out_dir=tmp_path / "part", resume=True)
    assert all(torch.allclose(v, _weights(rest.checkpoint)[k], atol=1e-6) for k, v in got.items())
    with pytest.raises(trainer.TrainError, match="optim.ema"):
        trainer.train(tiny_cfg("optim.ema=1.5"), ds, out_dir=tmp_path / "bad")


class _InterruptAt(torch.utils.data.Dataset):
    """Sends this process SIGINT (Ctrl-C) when sample number ``at`` is fetched."""

    def __init__(self, base, at: int) -> None:
        self.base, self.at, self.count = base, at, 0

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        self.count += 1
        if self.count == self.at:
            os.kill(os.getpid(), signal.SIGINT)
        return self.base[i]


def test_ctrl_c_saves_and_exits_cleanly_then_resumes(tmp_path):
    ds = _InterruptAt(LayeredPairs(16), at=4 * 2 + 1)  # during the fetch of step 3's batch
    cfg = tiny_cfg("schedule.steps=8")
    before = signal.getsignal(signal.SIGINT)  # default_int_handler, or SIG_IGN under nohup / a background job
    result = trainer.train(cfg, ds, out_dir=tmp_path)
    assert result.interrupted and result.step == 3
    assert trainer.load_state(tmp_path / "state.pt")["step"] == 3 and result.checkpoint.is_file()
    assert signal.getsignal(signal.SIGINT) is before  # handler restored
    again = trainer.train(cfg, LayeredPairs(16), out_dir=tmp_path, resume=True)
    assert again.step == 8 and not again.interrupted


def test_setup_errors_are_one_clear_error(tmp_path):
    with pytest.raises(trainer.TrainError, match="fewer than one step"):
        trainer.train(tiny_cfg("schedule.steps=2"), LayeredPairs(2), out_dir=tmp_path)
    with pytest.raises(trainer.TrainError, match="no training state"):
        trainer.train(tiny_cfg(), LayeredPairs(8), out_dir=tmp_path / "none", resume=True)
    cfg = tiny_cfg()
    cfg["augment"]["rotate"] = 1.0
    with pytest.raises(trainer.TrainError, match="augment key"):
        trainer.train(cfg, LayeredPairs(8), out_dir=tmp_path)


@pytest.mark.slow
def test_cli_trains_on_synthetic_scenes_with_worker_processes(tmp_path, capsys):
    from cot_stereo_ros.train import main

    out = tmp_path / "run"
    args = [sys.executable, "-m", "cot_stereo_ros.train", "--out", str(out),
            "--set", "dataset.synthetic={render_scale: 0.1}", "--set", "dataset.pairs=2", "--set", "dataset.val_pairs=0",
            "--set", "data.batch_size=1", "--set", "data.crop=[32, 96]", "--set", "data.workers=1",
            "--set", "model.options={max_disp: 32}", "--set", "schedule.steps=2", "--set", "log.progress=false",
            "--set", "log.tensorboard=false"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    done = subprocess.run(args, capture_output=True, text=True, timeout=240, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "step 2/2" in done.stdout and (out / "network_a.pt").is_file()
    assert main(["--resume", str(out), "--set", "coteach.l1=5"]) == 2
    assert "error: --resume continues the saved run exactly and cannot change coteach.l1" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "x"), "--set", "nosuch.key=1"]) == 2
    assert "unknown config key 'nosuch'" in capsys.readouterr().err


DDP_SCRIPT = """
import hashlib, os, sys
import torch
sys.path.insert(0, {test_dir!r})
from test_coteach import LayeredPairs
from test_trainer import tiny_cfg
from cot_stereo_ros.training.trainer import train
torch.set_num_threads(1)
result = train(tiny_cfg("schedule.steps=3", "data.batch_size=2"), LayeredPairs(8), out_dir={out!r})
h = hashlib.sha256()
for net in result.networks:
    for k, v in sorted(net.state_dict().items()):
        h.update(k.encode()); h.update(v.detach().cpu().numpy().tobytes())
open(os.path.join({out!r}, "rank%s.sha" % os.environ["RANK"]), "w").write(h.hexdigest())
"""


@pytest.mark.slow
def test_two_gloo_processes_under_torchrun_end_with_identical_weights(tmp_path):
    script = tmp_path / "ddp_run.py"
    script.write_text(DDP_SCRIPT.format(test_dir=str(Path(__file__).parent), out=str(tmp_path)))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(script)],
                          capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    digests = [(tmp_path / f"rank{r}.sha").read_text() for r in (0, 1)]
    assert digests[0] == digests[1]
    state = trainer.load_state(tmp_path / "state.pt")
    assert state["step"] == 3 and len(state["nets"]) == 2


def test_dataset_source_may_list_several_folders(tmp_path):
    from cot_stereo_ros.datasets.readers import save_synthetic_folder
    from cot_stereo_ros.synthetic.scenes import render_pair
    from cot_stereo_ros.train import build_datasets

    cfg = {"render_scale": 0.1}
    a = save_synthetic_folder([render_pair(s, cfg) for s in (1, 2)], tmp_path / "a")
    b = save_synthetic_folder([render_pair(s, cfg) for s in (3, 4, 5)], tmp_path / "b")
    train, val = build_datasets({"source": [str(a), str(b)], "layout": None, "val_pairs": 1})
    assert len(train) == 4 and len(val) == 1  # validation: the last pair of the last folder
    seen = {float(train[i]["left"].sum()) for i in range(4)}
    assert float(val[0]["left"].sum()) not in seen
    with pytest.raises(Exception, match="nope"):
        build_datasets({"source": [str(a), str(tmp_path / "nope")], "layout": None, "val_pairs": 1})


def test_proxy_sources_join_the_mix_with_sgbm_targets_not_their_truth(tmp_path):
    """Real pairs without labels (dataset.proxy_sources) enter supervised training with confident SGBM
    matches as targets; a folder's own ground truth is never read."""
    from cot_stereo_ros.datasets.readers import save_synthetic_folder
    from cot_stereo_ros.synthetic.scenes import render_pair
    from cot_stereo_ros.proxy import proxy_labels
    from cot_stereo_ros.train import build_datasets

    cfg = {"render_scale": 0.3}
    a = save_synthetic_folder([render_pair(s, cfg) for s in (1, 2)], tmp_path / "a")
    real = save_synthetic_folder([render_pair(s, cfg) for s in (7,)], tmp_path / "real")  # stands in for a drive
    train, _ = build_datasets({"source": [str(a)], "layout": None, "val_pairs": 0,
                               "proxy_sources": [str(real)], "proxy_repeat": 3})
    assert len(train) == 2 + 3
    sample = train[2]
    pair = render_pair(7, cfg)
    d, ok = proxy_labels(pair.left, pair.right)
    assert torch.equal(sample["valid"][0], torch.from_numpy(ok)) and torch.equal(sample["disp"][0], torch.from_numpy(d))
    assert not torch.equal(sample["disp"][0][ok], torch.from_numpy(pair.disp_left)[torch.from_numpy(ok)])


def test_provenance_names_the_training_folders(tmp_path):
    from torch.utils.data import ConcatDataset, Subset

    from cot_stereo_ros.datasets.torch_datasets import FolderStereoDataset, SyntheticStereoDataset
    from cot_stereo_ros.datasets.readers import save_synthetic_folder
    from cot_stereo_ros.synthetic.scenes import render_pair

    a = save_synthetic_folder([render_pair(s, {"render_scale": 0.1}) for s in (1, 2)], tmp_path / "a")
    ds = ConcatDataset([FolderStereoDataset(a), Subset(SyntheticStereoDataset(3, seed=7), [0, 1])])
    text = trainer.describe_dataset(ds)
    assert f"synthetic folder {a} (2 pairs)" in text and "3 synthetic scenes (seed 7" in text and "2 of them" in text


def test_occluded_pixel_prior_is_a_frozen_copy_of_the_start(tmp_path):
    ds = LayeredPairs(16)
    on = trainer.train(tiny_cfg("schedule.steps=3", "coteach.l3=1.0", "checkpoint.every=1"), ds, out_dir=tmp_path / "on")
    rows = [r for r in on.history if "pr_A" in r]
    assert rows and all(r["pr_A"] >= 0 for r in rows) and any(r["pr_A"] > 0 for r in rows)
    state = torch.load(tmp_path / "on" / "state.pt", weights_only=True)
    torch.manual_seed(0)  # network A's initialisation in the trainer (seed 0): the prior must still be it
    from cot_stereo_ros.models import build_model

    start = build_model("fast", max_disp=16).state_dict()
    assert all(torch.equal(v, start[k]) for k, v in state["prior"].items())
    assert not all(torch.equal(v, start[k]) for k, v in state["nets"][0].items())  # A itself moved
    off = trainer.train(tiny_cfg("schedule.steps=1"), ds, out_dir=tmp_path / "off")
    assert all(r.get("pr_A", 0.0) == 0.0 for r in off.history)
    with pytest.raises(trainer.TrainError, match="l3"):
        trainer.train(tiny_cfg("coteach.l3=-1"), ds, out_dir=tmp_path / "bad")


def test_a_bad_zoom_setting_is_one_train_error(tmp_path):
    with pytest.raises(trainer.TrainError, match="data.zoom"):
        trainer.train(tiny_cfg("data.zoom=[1.5, 0.5]", "schedule.steps=1"), LayeredPairs(4, seed=0), None, out_dir=tmp_path)


def test_the_zoom_is_in_the_provenance_of_a_run_that_used_it(tmp_path):
    from cot_stereo_ros.models import load_checkpoint
    trainer.train(tiny_cfg("coteach.mode=supervised", "data.zoom=[0.9, 1.1]", "data.crop=[24, 48]", "schedule.steps=1"),
                  LayeredPairs(4, seed=0), None, out_dir=tmp_path / "zoom")
    recipe = load_checkpoint(tmp_path / "zoom" / "network_a.pt")[1]["provenance"]["recipe"]
    assert recipe["zoom"] == [0.9, 1.1] and recipe["zoom_stretch"] == 0.0
    trainer.train(tiny_cfg("coteach.mode=supervised", "schedule.steps=1"), LayeredPairs(4, seed=0), None,
                  out_dir=tmp_path / "plain")
    assert "zoom" not in load_checkpoint(tmp_path / "plain" / "network_a.pt")[1]["provenance"]["recipe"]


class _Clock:
    """A stand-in for the trainer's ``time`` module: every reading is ``tick`` seconds after the last."""

    def __init__(self, tick: float) -> None:
        self.t, self.tick = 0.0, tick

    def monotonic(self) -> float:
        self.t += self.tick
        return self.t


def test_replanned_steps_fit_the_time_left_at_the_measured_speed():
    from cot_stereo_ros.training.schedule import ScheduleError, replanned_steps

    # the first (warm-up) step is left out; the median of the rest is 2 s: 0.95 * 100 / 2 = 47 more
    assert replanned_steps(10, 500, [9.0, 2.0, 2.1, 1.9, 30.0, 1.8], 100.0, 0.25) == 57
    assert replanned_steps(10, 60, [9.0, 2.0, 2.0], 100.0, 0.25) is None  # within 25 % of the plan
    assert replanned_steps(10, 20, [1.0, 0.1, 0.1], 100.0, 0.25, max_steps=300) == 300  # the cap
    assert replanned_steps(10, 500, [1.0, 5.0], -3.0, 0.25) == 11  # out of time: never below step + 1
    assert replanned_steps(0, 500, [2.0], 100.0, 0.0) == 47  # one step: it is the measurement
    with pytest.raises(ScheduleError, match="at least one step"):
        replanned_steps(3, 10, [], 100.0, 0.25)
    with pytest.raises(ScheduleError, match="tolerance"):
        replanned_steps(3, 10, [1.0], 100.0, -1)


@pytest.mark.slow
def test_a_run_planned_too_long_replans_to_its_time_budget_and_resumes_so(tmp_path, monkeypatch):
    """1,000 steps planned, 1 s per step measured, 30 s of budget: the run re-plans at step 4 and
    ends its (shorter) schedule, the lr decayed to its end, instead of being cut by the clock."""
    import types

    monkeypatch.setattr(trainer, "time", types.SimpleNamespace(monotonic=_Clock(0.5).monotonic))  # 2 readings a step
    ds = LayeredPairs(16)
    plan = ["schedule.steps=1000", "schedule.threshold_unit=step", "budget.time_s=30", "budget.replan_at=4",
            "optim.lr_final_ratio=0.1"]
    part = trainer.train(tiny_cfg(*plan, "budget.steps=8"), ds, out_dir=tmp_path)
    assert part.step == 8 and 10 < part.total_steps < 40 and not part.interrupted
    row = next(h for h in part.history if "replanned_to" in h)
    assert row["step"] == 4 and row["replanned_from"] == 1000 and row["replanned_to"] == part.total_steps
    assert row["measured_step_s"] == pytest.approx(1.0)
    # resumed with the original plan: the saved (re-planned) length holds, and it is not re-planned again
    rest = trainer.train(tiny_cfg(*plan), ds, out_dir=tmp_path, resume=True)
    assert rest.step == rest.total_steps == part.total_steps and not rest.interrupted
    assert sum("replanned_to" in h for h in rest.history) == 1
    last = next(h for h in reversed(rest.history) if "lr" in h)
    assert last["lr"] == pytest.approx(1e-3 * 0.1 ** ((rest.total_steps - 1) / rest.total_steps))


def test_a_run_on_plan_is_not_replanned(tmp_path, monkeypatch):
    import types

    monkeypatch.setattr(trainer, "time", types.SimpleNamespace(monotonic=_Clock(0.5).monotonic))
    cfg = tiny_cfg("schedule.steps=6", "budget.time_s=7", "budget.replan_at=2")  # 6 steps of 1 s fit 7 s
    result = trainer.train(cfg, LayeredPairs(8), out_dir=tmp_path)
    assert result.step == result.total_steps == 6 and not any("replanned_to" in h for h in result.history)

"""`tio-gym stress` on a small dataset and small untrained checkpoints: the sweep's plumbing, resume,
the Ray backend against the local one, and bad input. The figures' values come from the real run."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from envs.simulation import SimConfig
from estimator.checkpoint import save_checkpoint
from estimator.data import segment_sequences
from estimator.model import TIOFormer, TIOFormerConfig
from tio_gym.cli import main
from tio_gym.collect import collect, plan_jobs
from tio_gym.training import VARIANTS, load_split
from tio_gym.stress import degrade_sequence, plan, stress
from tio_gym.stress_config import StressConfig, load_config

SMALL = dict(d_model=32, cnn_channels=(8, 8, 16), imu_channels=(8, 16, 16), view_ff=32, temporal_ff=48,
             summary_hidden=32, head_hidden=32, temporal_layers=2)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Four 30 s random flights and one circle (test) in the empty room."""
    out = tmp_path_factory.mktemp("stress_ds")
    jobs = plan_jobs("empty_room", "random", 4, seed=21, duration_s=30.0)
    jobs += plan_jobs("empty_room", "circle", 1, seed=60, duration_s=30.0)
    assert collect(jobs, out, SimConfig(), progress=False)["written"] == 5
    return out


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> Path:
    """Small untrained models with each needed variant's fusion (plumbing, not accuracy)."""
    folder = tmp_path_factory.mktemp("ckpts")
    for seed, name in enumerate(("tio_former", "concat", "no_aug", "concat_no_aug", "imu_only")):
        torch.manual_seed(seed)
        cfg = TIOFormerConfig(fusion=VARIANTS[name].model.fusion, inputs=VARIANTS[name].model.inputs, **SMALL)
        save_checkpoint(folder / f"{name}.pt", TIOFormer(cfg).eval())
    return folder


def _config(dataset: Path, checkpoints: Path, **kw) -> StressConfig:
    base = dict(data=str(dataset), checkpoints=str(checkpoints), seeds=(0, 1), view_counts=(2, 6),
                view_modes=("persistent", "random"), pixel_ratios=(0.5,), max_segments=3, scenes=("empty_room",),
                closed_degradations=("", "view_loss=2:persistent"), closed_episodes=1, closed_max_steps=20,
                sensor_data=())
    return StressConfig(**(base | kw))


def test_degrading_a_recorded_flight_follows_the_string(dataset):
    seq = load_split(dataset, "test")[0]
    same = degrade_sequence(seq, "", np.random.default_rng(0))
    assert np.array_equal(same.range_mm, seq.range_mm) and np.array_equal(same.status, seq.status)
    blind = degrade_sequence(seq, "view_loss=6:persistent", np.random.default_rng(0))
    assert (blind.status == 255).all() and (blind.range_mm == 0).all()
    two = degrade_sequence(seq, "view_loss=2:persistent", np.random.default_rng(3))
    lost = (two.status == 255).all(axis=(0, 2, 3)) & ~(seq.status == 255).all(axis=(0, 2, 3))
    assert lost.sum() == 2  # the same two views blind in every frame
    assert np.array_equal(two.pos, seq.pos) and np.array_equal(two.imu, seq.imu)
    with pytest.raises(ValueError, match="closed loop"):
        degrade_sequence(seq, "imu_noise=2", np.random.default_rng(0))


@pytest.mark.slow
def test_sweep_writes_report_results_and_figures_with_counts(dataset, checkpoints, tmp_path):
    # no_return=glass in a room without glass: the loop sees nothing different, and the report says so.
    cfg = _config(dataset, checkpoints, closed_degradations=("", "view_loss=2:persistent", "no_return=glass"))
    s = stress(cfg, tmp_path / "s", progress=False)
    n_segs = min(3, len(segment_sequences(load_split(dataset, "test"))))
    views = s["views"]["tio_former"]["rows"]
    assert [(r["mode"], r["level"]) for r in views] == [(None, 0), ("persistent", 2), ("persistent", 6),
                                                       ("random", 2), ("random", 6)]
    assert views[0]["rel_ate_pct"]["mean"] == 0.0 and views[0]["ate_ratio"]["mean"] == 1.0
    for r in views[1:]:
        assert r["ate_p"]["n"] == 2 and r["segments"] == n_segs and np.isfinite(r["rel_ate_pct"]["mean"])
        assert r["rel_ate_pct"]["mean"] == pytest.approx(100 * (r["ate_p"]["mean"] / s["views"]["tio_former"]
                                                                ["clean_ate_p"] - 1))
    assert set(s["views_headline"]) == {"tio_former", "concat"}
    assert s["pixels_headline"]["no_aug"]["ratio"] == 0.5
    closed = s["closed"]
    assert [(r["state_source"], r["degradation"]) for r in closed] == [
        ("ground_truth", ""), ("imu_only", ""), ("estimator", ""), ("estimator", "view_loss=2:persistent"),
        ("estimator", "no_return=glass")]
    assert all(r["episodes"] == 2 for r in closed)  # 1 scene x 2 seeds x 1 episode
    assert [r["same_as_clean_scenes"] for r in closed] == [[], [], [], [], ["empty_room"]]
    att = s["attention"]
    rows = np.array(att["mean"], dtype=float)
    seen = np.array(att["frames"]) > 0
    assert seen.any() and np.allclose(rows[seen].sum(axis=1), 1.0)  # attention rows are distributions
    out = tmp_path / "s"
    report = (out / "report.md").read_text()
    for heading in ("## Lost views", "## Missing pixels", "## Closed loop", "## View attention"):
        assert heading in report
    assert "57 %" in report  # the paper's figure stands beside ours
    assert "Under `no_return=glass` every episode in empty_room is identical to its clean episode" in report
    assert s["reference"]["segments"] == n_segs and "holding the initial pose (zero motion)" in report
    assert s["reference_imu"]["segments"] == n_segs and "The learned IMU-only model (`imu_only`)" in report
    for png in ("views.png", "pixels.png", "closed.png", "attention.png"):
        assert (out / png).stat().st_size > 1000
    assert json.loads((out / "results.json").read_text())["run"]["cells"] == len(plan(cfg))


def test_an_interrupted_sweep_resumes_from_its_finished_cells(dataset, checkpoints, tmp_path):
    cfg = _config(dataset, checkpoints, closed_degradations=(), attention_variant="", pixel_ratios=())
    first = stress(cfg, tmp_path / "s", progress=False)
    cells = sorted((tmp_path / "s" / "cells").glob("*.json"))
    assert len(cells) == len(plan(cfg))
    for path in cells[::2]:  # as if the run had stopped before these
        path.unlink()
    cells[1].write_text("{trunc")  # a cell file cut short is redone
    again = stress(cfg, tmp_path / "s", progress=False)
    assert again["run"]["resumed"] == len(cells) - len(cells[::2]) - 1
    assert again["views"] == first["views"]


@pytest.mark.slow
def test_ray_backend_gives_the_local_results(dataset, checkpoints, tmp_path):
    pytest.importorskip("ray")
    cfg = _config(dataset, checkpoints, seeds=(0,), view_modes=("random",), pixel_ratios=(), attention_variant="",
                  closed_degradations=("view_loss=2:random",))
    local = stress(cfg, tmp_path / "local", workers=1, progress=False)
    remote = stress(cfg, tmp_path / "ray", backend="ray", workers=2, progress=False)
    assert remote["views"] == local["views"] and remote["closed"] == local["closed"]
    jobs = plan_jobs("empty_room", "random", 2, seed=3, duration_s=10.0)
    collect(jobs, tmp_path / "c_local", SimConfig(), progress=False)
    collect(jobs, tmp_path / "c_ray", SimConfig(), progress=False, backend="ray", workers=2)
    for job in jobs:
        a, b = (load_split_file(tmp_path / d / job.file) for d in ("c_local", "c_ray"))
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def load_split_file(path: Path) -> dict:
    import h5py

    with h5py.File(path, "r") as f:
        return {k: f["frames"][k][()] for k in f["frames"]}


def test_sweep_file_with_unknown_keys_or_impossible_values_is_refused(tmp_path, dataset, checkpoints):
    bad = tmp_path / "bad.yaml"
    bad.write_text("seeds: [0]\nlost_views: [1, 2]\n")
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['lost_views'\]"):
        load_config(bad)
    for text, message in (("view_counts: [7]", "not a number of lost views"),
                          ("pixel_ratios: [1.5]", "missing-pixel fraction"),
                          ("closed_degradations: ['view_loss=2:sideways']", "sideways"),
                          ("seeds: 3", "expected a list"), ("- 1\n- 2", "expected a mapping"),
                          ("closed_reference_shaping: 1", "expected true or false"),
                          ("closed_runtime: tensorrt", "closed_runtime='tensorrt'"),
                          ("closed_rotation: compass", "closed_rotation='compass'")):
        bad.write_text(text)
        with pytest.raises(ValueError, match=message):
            load_config(bad)
    good = tmp_path / "good.yaml"
    good.write_text("seeds: [4]\nclosed_degradations: [null, 'pixel_loss=0.3:patch']\n")
    cfg = load_config(good)
    assert cfg.seeds == (4,) and cfg.closed_degradations == ("", "pixel_loss=0.3:patch")
    assert dataclasses.replace(cfg, seeds=(0,)).view_variants == ("tio_former", "concat")


def test_closed_cells_fly_the_loop_their_config_names(dataset, checkpoints, monkeypatch):
    import tio_gym.fly
    from tio_gym.stress import run_cell

    cfg = _config(dataset, checkpoints, closed_reference_shaping=False, closed_runtime="torch", closed_rotation="model")
    closed = [c for c in plan(cfg) if c.experiment == "closed"]
    shaped = [c for c in plan(_config(dataset, checkpoints)) if c.experiment == "closed"]
    assert [c.key for c in closed] != [c.key for c in shaped]  # a resumed sweep never mixes the two loops
    seen = []

    class Stop(Exception):
        pass

    def fake_make_env(env_id, **kw):
        seen.append(kw["flight_config"])
        raise Stop

    monkeypatch.setattr(tio_gym.fly, "make_env", fake_make_env)
    for config, cells in ((cfg, closed), (_config(dataset, checkpoints), shaped)):
        estimator_cell = next(c for c in cells if c.variant == "tio_former")
        with pytest.raises(Stop):
            run_cell((estimator_cell, config))
    assert [(f.action.reference_shaping, f.estimator_runtime, f.estimator_rotation) for f in seen] == [
        (False, "torch", "model"), (True, "auto", "gyro")]  # the defaults: shaped, the envs' runtime and rotation


@pytest.mark.parametrize("extra, message", [
    (["--config", "{yaml}"], "unknown key"),
    (["--checkpoints", "{empty}"], "train-estimator --data"),
    (["--backend", "ray", "--address", "127.0.0.1:9"], "cannot reach the Ray cluster at 127.0.0.1:9"),
    (["--address", "127.0.0.1:9"], "--address needs --backend ray"),
])
def test_stress_cli_errors_are_one_line(extra, message, tmp_path, dataset, checkpoints, capsys):
    (tmp_path / "sweep.yaml").write_text("colour: red\n")
    (tmp_path / "empty").mkdir()
    extra = [e.format(yaml=tmp_path / "sweep.yaml", empty=tmp_path / "empty") for e in extra]
    argv = ["stress", "--preset", "quick", "--data", str(dataset), "--checkpoints", str(checkpoints),
            "--out", str(tmp_path / "o"), *extra]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err


def test_a_missing_sensor_model_folder_names_the_collect_command_and_none_turns_it_off(
        tmp_path, dataset, checkpoints, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the default sensor folders (data/paper-...-test) are relative: none here
    argv = ["stress", "--preset", "open_loop", "--data", str(dataset), "--checkpoints", str(checkpoints),
            "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith("data/paper-flightx0-test: no dataset there (the sensors experiment's test paths); "
                            "record it with `tio-gym collect --preset paper --realism flight:0 --split test`, or "
                            "leave the experiment out with --sensor-data none")
    (tmp_path / "empty").mkdir()
    assert main([*argv, "--sensor-data", "none", "--checkpoints", str(tmp_path / "empty")]) == 2
    assert "train-estimator --data" in capsys.readouterr().err  # past the sensors check, to the checkpoints'


def test_paper_verdicts_say_when_the_simulation_agrees_disagrees_or_cannot_tell():
    from tio_gym.stress_report import _pixels_verdict, _views_verdict

    head = {"tio_former": {"fusion": "cross_attention", "mean_rel_ate_pct": 20.0},
            "concat": {"fusion": "concat", "mean_rel_ate_pct": 60.0}}
    assert "agrees with the paper" in _views_verdict(head, {"tio_former": 0.5, "concat": 0.6}, 1.0)
    assert "does not reproduce" in _views_verdict(head, {"tio_former": 0.95, "concat": 0.6}, 1.0)
    flipped = {"tio_former": dict(head["tio_former"], mean_rel_ate_pct=70.0), "concat": head["concat"]}
    assert "disagrees with the paper's direction" in _views_verdict(flipped, {"tio_former": 0.5, "concat": 0.6}, 1.0)
    stat = lambda m: {"mean": m, "std": 0.0, "n": 3}  # noqa: E731
    px = {"tio_former": {"augment": True, "fusion": "cross_attention", "ratio": 0.7, "ate_ratio": stat(1.4),
                         "failure_pct": stat(10.0)},
          "no_aug": {"augment": False, "fusion": "cross_attention", "ratio": 0.7, "ate_ratio": stat(3.1),
                     "failure_pct": stat(70.0)},
          "concat": {"augment": True, "fusion": "concat", "ratio": 0.7, "ate_ratio": stat(2.6), "failure_pct": stat(0.0)}}
    text = _pixels_verdict(px, {"tio_former": 0.5, "no_aug": 0.5}, 1.0)
    assert "cross_attention fusion: augmented 1.40x" in text and "concat fusion" not in text  # concat has no pair
    assert "stays under the bound" in text and "diverges (as the paper)" in text and "holding still" not in text
    text = _pixels_verdict(px, {"tio_former": 0.97, "no_aug": 0.5}, 1.0)
    assert "no better than holding still (tio_former 0.970 m" in text
    calm = dict(px, no_aug=dict(px["no_aug"], ate_ratio=stat(2.0), failure_pct=stat(1.0)))
    text = _pixels_verdict(calm, {"tio_former": 0.5, "no_aug": 0.5}, 1.0, imu_only=0.9)
    assert "does not diverge here" in text and "It ends at 1.000 m, against 0.900 m" in text and "1.80x" in text


def test_sensors_experiment_scores_each_sensor_model_against_the_training_one(dataset, checkpoints, tmp_path):
    from envs.realism import sim_config

    # The circle's path recorded without sensor noise: same trajectory, another sensor model.
    other = tmp_path / "no_noise"
    collect(plan_jobs("empty_room", "circle", 1, seed=60, duration_s=30.0), other, SimConfig().without_noise(),
            progress=False)
    flight = tmp_path / "flight"
    collect(plan_jobs("empty_room", "circle", 1, seed=60, duration_s=30.0), flight, sim_config("flight:0.5"),
            progress=False)
    config = _config(dataset, checkpoints, view_counts=(), pixel_ratios=(), closed_degradations=(),
                     attention_variant="", sensor_data=(str(other), str(flight)), max_segments=None)
    assert config.experiments == ("sensors",)
    summary = stress(config, tmp_path / "out", progress=False)
    rows = summary["sensors"]["tio_former"]["rows"]
    assert [r["sensor"] for r in rows] == ["datasheet", "datasheet, no noise", "flight:0.5"]
    assert rows[0]["ate_ratio"] == pytest.approx(1.0)
    assert all(r["segments"] >= 1 and np.isfinite(r["ate_p"]) for r in rows)
    assert "| datasheet, no noise |" in (tmp_path / "out" / "report.md").read_text()


def test_a_missing_checkpoint_names_the_recipe_command_that_makes_it(tmp_path):
    config = StressConfig(data=str(tmp_path / "data"), checkpoints=str(tmp_path / "empty"))
    with pytest.raises(FileNotFoundError, match=r"(\w+)\.pt is missing; make it with `tio-gym train-estimator "
                                                r"--recipe flight --variant \1 --data data/flight data/flight_s500 "):
        plan(config)


def test_a_compared_variant_without_its_checkpoint_is_left_out_and_named(dataset, checkpoints, tmp_path):
    import shutil

    folder = tmp_path / "ckpts"
    shutil.copytree(checkpoints, folder)
    (folder / "no_aug.pt").unlink()
    cfg = _config(dataset, folder, view_counts=(), closed_degradations=(), attention_variant="", seeds=(0,))
    s = stress(cfg, tmp_path / "s", progress=False)
    assert set(s["pixels"]) == {"tio_former", "concat", "concat_no_aug"}
    assert list(s["run"]["left_out"]) == ["no_aug"]
    assert "--recipe flight --variant no_aug" in s["run"]["left_out"]["no_aug"]
    assert "Left out of its comparison, `no_aug`: checkpoint" in (tmp_path / "s" / "report.md").read_text()
    for name in ("tio_former", "concat", "concat_no_aug"):
        (folder / f"{name}.pt").unlink()
    with pytest.raises(FileNotFoundError, match="tio_former.pt is missing"):
        stress(cfg, tmp_path / "t", progress=False)

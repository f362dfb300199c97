"""The estimator harness end to end on a small collected dataset: train, ship, evaluate, export, errors."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from envs.simulation import SimConfig
from estimator.evaluate import CONDITIONS, INPUT_ABLATIONS
from estimator.imu_calibration import imu_rest_offset
from tio_gym.cli import main
from tio_gym.collect import plan_jobs, collect
from tio_gym.evaluation import ABLATION_LABELS, markdown_table
from tio_gym.model_card import recipe_command
from tio_gym import recipes
from tio_gym.recipes import Recipe, Stage, train_recipe
from tio_gym.training import VARIANTS, load_split, train_variant

pytestmark = pytest.mark.slow  # a collected dataset and trained checkpoints behind every test


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory) -> Path:
    """Seven 30 s random flights (train/val/test = 5/1/1) and one circle (test) in the empty room."""
    out = tmp_path_factory.mktemp("est_ds")
    jobs = plan_jobs("empty_room", "random", 7, seed=11, duration_s=30.0)
    jobs += plan_jobs("empty_room", "circle", 1, seed=50, duration_s=30.0)
    summary = collect(jobs, out, SimConfig(), progress=False)
    assert summary["written"] == 8
    return out


@pytest.fixture(scope="module")
def trained(small_dataset, tmp_path_factory) -> Path:
    """A checkpoint folder holding a TIO-Former trained for two optimiser steps (plumbing, not accuracy)."""
    runs = tmp_path_factory.mktemp("runs")
    s = train_variant("naive", small_dataset, runs, epochs=1, max_steps_per_epoch=2, progress=False, threads=1)
    ckpt = runs / "ckpts"
    ckpt.mkdir()
    (ckpt / "naive.pt").write_bytes(Path(s["best_path"]).read_bytes())
    (ckpt / "naive.train.json").write_text(json.dumps(s, default=str))
    return ckpt


def test_splits_load_as_flight_sequences(small_dataset):
    train, val, test = (load_split(small_dataset, s) for s in ("train", "val", "test"))
    assert (len(train), len(val), len(test)) == (5, 1, 2)
    assert {s.trajectory for s in test} == {"random", "circle"}
    assert train[0].range_mm.shape[1:] == (6, 8, 8) and train[0].imu.shape[1:] == (8, 6)
    # The at-rest offsets come from the raw stream's still start-up samples (t <= 0), not frame 0's window.
    path = sorted(small_dataset.glob("*.h5"))[0]
    with h5py.File(path, "r") as f:
        t, gyro, acc = f["imu/t"][()], f["imu/gyro"][()], f["imu/acc"][()]
    seq = next(s for s in train + val + test if s.name == path.stem)
    assert (t <= 0).sum() == 1001  # SimConfig.rest_s = 5 s at 200 Hz
    np.testing.assert_allclose(seq.imu_offset, imu_rest_offset(np.concatenate([gyro, acc], 1)[t <= 0]))
    assert not np.allclose(seq.imu_offset, imu_rest_offset(seq.imu[0]))


def test_eval_writes_the_main_table_with_dead_reckoning_and_each_checkpoint(small_dataset, trained, tmp_path):
    out = tmp_path / "eval"
    assert main(["eval-estimator", "--data", str(small_dataset), "--checkpoints", str(trained),
                 "--out", str(out), "--json", "--model-card"]) == 0
    report = json.loads((out / "results.json").read_text())
    methods = [r["method"] for r in report["rows"]]
    assert methods == ["IMU dead reckoning", "zero motion (reference)", VARIANTS["naive"].label,
                       f"{VARIANTS['naive'].label}, gyro attitude"]  # the model's translation on the gyro's attitude
    for r in report["rows"]:
        assert r["num_sequences"] >= 1 and np.isfinite(r["ate_p"]) and r["ate_p"] > 0
    table = (out / "table.md").read_text()
    assert table.startswith("| Method | ATE_p (m)") and "IMU dead reckoning" in table
    assert list(out.glob("traj_*.png"))
    card = (trained / "MODEL_CARD.md").read_text()
    assert "--variant naive --epochs 1 --aux-start 0.35 --aux-full 0.65 --ship" in card and "| IMU dead reckoning |" in card
    by_condition = report["agreement_by_condition"][VARIANTS["naive"].label]
    assert set(by_condition) == set(CONDITIONS)
    assert all(len(c["slope"]) == 3 and len(c["num_windows"]) == 3 for c in by_condition.values())
    assert "| method | " + " | ".join(CONDITIONS) + " |" in card
    env = report["envelope"]  # 30 s random flights at the paper's pace: under the generator's 1 m/s limit
    assert 0.0 < env["speed_mps_p50"] <= env["speed_mps_p99"] <= env["speed_mps_max"] < 1.2
    assert 0.0 < env["tilt_deg_max"] < 35.0 and "The flights' envelope" in card
    assert set(report["ate_by_trajectory"]["naive"]) == {"random", "circle"}
    assert "ATE_p by trajectory kind" in card and "| method | circle | random |" in card
    by_kind = report["agreement_by_trajectory"][VARIANTS["naive"].label]
    assert set(by_kind) == {"random", "circle"} and all(len(a["slope"]) == 3 for a in by_kind.values())
    assert "By trajectory kind: the one-second slope" in card
    ablation = report["input_ablation"]  # the only fused checkpoint here is naive: probed with each ablation
    label = VARIANTS["naive"].label
    assert ablation["variant"] == "naive"
    assert [r["method"] for r in ablation["rows"]] == [label] + [f"{label}, {ABLATION_LABELS[m]}" for m in INPUT_ABLATIONS]
    assert ablation["rows"][0] == report["rows"][2]
    assert all(len(ablation["slope_1s"][r["method"]]) == 3 for r in ablation["rows"])
    assert "## What the fused model draws on" in card and f"| {label}, {ABLATION_LABELS['tof_static']} |" in card


def test_export_onnx_reports_parity_over_test_flights(small_dataset, trained, tmp_path, monkeypatch):
    import tio_gym.evaluation as est

    monkeypatch.setattr(est, "CHECKPOINT_DIR", trained)
    res = est.export_and_check("naive", tmp_path, small_dataset, flights=1)
    assert Path(res["path"]).is_file() and res["flights"] == 1
    assert res["max_pos_discrepancy_m"] < 1e-3


def test_markdown_table_formats_rows():
    row = {"method": "X", "ate_p": 0.1234, "ate_p_aligned": 0.0567, "rpe_p": 0.00391, "rpe_r_deg": 0.5,
           "edr_pct": 7.181, "failure_rate_pct": 0.0, "num_sequences": 3}
    assert markdown_table([row]).splitlines()[-1] == "| X | 0.123 | 0.057 | 0.0039 | 0.500 | 7.18 | 0.0 | 3 |"
    del row["ate_p_aligned"]  # a row of a report written without the aligned ATE
    assert markdown_table([row]).splitlines()[-1] == "| X | 0.123 | - | 0.0039 | 0.500 | 7.18 | 0.0 | 3 |"


@pytest.mark.parametrize("argv, message", [
    (["train-estimator", "--data", "{data}", "--variant", "bogus"], "argument --variant: invalid choice: 'bogus'"),
    (["train-estimator", "--data", "{data}", "--variant", "tof_only", "--warm-start", "{empty}/none.pt"],
     "is not a file"),
    (["eval-estimator", "--data", "{empty}"], "no manifest.json"),
    (["eval-estimator", "--data", "{data}", "--variants", "tof_only", "--checkpoints", "{empty}"], "no checkpoint"),
])
def test_estimator_commands_reject_bad_input(argv, message, small_dataset, tmp_path, capsys):
    argv = [a.format(data=small_dataset, empty=tmp_path) for a in argv]
    assert main(argv + ["--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_a_dataset_without_a_test_split_is_refused(small_dataset, tmp_path, capsys):
    manifest = json.loads((small_dataset / "manifest.json").read_text())
    manifest["files"] = [e for e in manifest["files"] if e["split"] != "test"]
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    assert main(["eval-estimator", "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "no 'test' split" in capsys.readouterr().err


def test_a_fine_tune_on_pooled_folders_records_its_lineage_for_the_model_card(small_dataset, trained, tmp_path):
    s = train_variant("naive", [small_dataset, small_dataset], tmp_path / "runs", epochs=1, max_steps_per_epoch=1,
                      progress=False, threads=1, init=trained / "naive.pt", window=96)
    assert s["train_flights"] == 2 * 5 and s["val_flights"] == 2 * 1
    assert s["data"] == f"{small_dataset} {small_dataset}"
    assert s["init"] == str(trained / "naive.pt") and s["init_from"]["epochs_run"] == 1
    assert "history" not in s["init_from"]
    ckpt = tmp_path / "ckpts"
    ckpt.mkdir()
    (ckpt / "naive.pt").write_bytes(Path(s["best_path"]).read_bytes())
    (ckpt / "naive.train.json").write_text(json.dumps(s, default=str))
    assert main(["eval-estimator", "--data", str(small_dataset), "--checkpoints", str(ckpt),
                 "--out", str(tmp_path / "eval"), "--model-card"]) == 0
    card = (ckpt / "MODEL_CARD.md").read_text()
    first = card.index(f"--data {small_dataset} --variant naive --epochs 1 --aux-start 0.35 --aux-full 0.65 --ship")
    second = card.index(f"--window 96 --init {trained / 'naive.pt'} --ship")
    assert first < second  # the run that made the init checkpoint comes first
    assert "| 1 + 1 |" in card  # epochs per run in the training table
    assert s["rest_s"] == {str(small_dataset): 5.0}  # SimConfig.rest_s of the collection, recorded per folder
    assert "| at rest before frame 0 |" in card and "| 5 s |" in card  # the still period of the last run's flights
    assert "| method | horizon | corr x |" in card


def test_a_warm_started_baseline_records_its_source_for_the_model_card(small_dataset, trained, tmp_path):
    s = train_variant("tof_only", small_dataset, tmp_path / "runs", epochs=1, max_steps_per_epoch=1,
                      progress=False, threads=1, warm_start=trained / "naive.pt")
    assert s["warm_start_from"]["path"] == str(trained / "naive.pt")
    assert len(s["warm_start_from"]["sha256"]) == 12 and s["init"] is None
    assert "view_encoder.net.0.weight" in s["warm_start"]["loaded"] and "fusion.query" in s["warm_start"]["kept"]
    ckpt = tmp_path / "ckpts"
    ckpt.mkdir()
    (ckpt / "tof_only.pt").write_bytes(Path(s["best_path"]).read_bytes())
    (ckpt / "tof_only.train.json").write_text(json.dumps(s, default=str))
    assert main(["eval-estimator", "--data", str(small_dataset), "--checkpoints", str(ckpt), "--variants", "tof_only",
                 "--out", str(tmp_path / "eval"), "--model-card"]) == 0
    card = (ckpt / "MODEL_CARD.md").read_text()
    assert f"--variant tof_only --epochs 1 --aux-start 0.35 --aux-full 0.65 --warm-start {trained / 'naive.pt'} --ship" in card
    assert f"was warm-started from `{trained / 'naive.pt'}` (SHA-256 `{s['warm_start_from']['sha256']}...`)" in card


def test_the_model_card_names_the_collect_command_of_each_preset_folder():
    from tio_gym.model_card import collect_command

    assert collect_command("data/paper_s500") == "tio-gym collect --preset paper --seed 500 --workers 2 --out data/paper_s500"
    assert collect_command("data/agile") == "tio-gym collect --preset agile --workers 2 --out data/agile"
    assert collect_command("data/curved") == "tio-gym collect --preset curved --workers 2 --out data/curved"
    assert collect_command("/tmp/mine").startswith("# /tmp/mine:")
    assert collect_command("data/flight_x1.4") == ("tio-gym collect --preset paper --workers 2 --realism flight:1.4 "
                                                   "--seed 2500 --out data/flight_x1.4")


def test_a_file_whose_imu_stream_starts_after_frame_0_is_refused(small_dataset, tmp_path):
    from tio_gym.dataset import DatasetError
    from tio_gym.training import _read_frames

    bad = tmp_path / "late.h5"
    bad.write_bytes(sorted(small_dataset.glob("*.h5"))[0].read_bytes())
    with h5py.File(bad, "r+") as f:
        f["imu/t"][...] = f["imu/t"][()] + 6.0  # past the 5 s still period: no sample at t <= 0
    with pytest.raises(DatasetError, match="no sample at or before frame 0"):
        _read_frames(bad)


def test_a_run_with_its_own_memory_and_position_horizons_records_them_and_the_card_repeats_them(small_dataset,
                                                                                               tmp_path):
    from tio_gym.model_card import train_command

    s = train_variant("tio_former", small_dataset, tmp_path / "runs", epochs=1, max_steps_per_epoch=1,
                      progress=False, threads=1, horizons_p=[8, 64], w_mh_p=0.2, memory="kv4_fifo2")
    assert s["train_config"]["loss"]["horizons_p"] == (8, 64) and s["train_config"]["loss"]["w_mh_p"] == 0.2
    assert s["model_config"]["memory"] == "kv4_fifo2"
    assert train_command("tio_former", s).endswith(" --memory kv4_fifo2 --horizons-p 8 64 --w-mh-p 0.2 --ship")
    with pytest.raises(ValueError, match="w_mh_p"):
        train_variant("naive", small_dataset, tmp_path / "bad", epochs=1, progress=False, w_mh_p=-1.0)


@pytest.fixture
def tiny_recipe(monkeypatch):
    r = Recipe("tiny", (Stage(1), Stage(1, window=32, lr=1e-4, aux_start=0.0, aux_full=0.0, horizons_p=(4, 8),
                                         w_mh_p=0.1)), geometry="range_flow_gated")
    monkeypatch.setitem(recipes.RECIPES, "tiny", r)
    return r


def test_a_recipe_runs_its_stages_in_order_each_from_the_last_best(small_dataset, tmp_path, tiny_recipe):
    s = train_recipe("tiny", "tof_only", small_dataset, tmp_path, max_steps_per_epoch=1, progress=False, threads=1)
    first = tmp_path / "stage1" / "tof_only" / "best.pt"
    assert s["recipe"] == {"name": "tiny", "stage": 2, "stages": 2}
    assert recipe_command("tof_only", s) == f"tio-gym train-estimator --recipe tiny --variant tof_only --data {s['data']} --ship"
    narrow = train_recipe("tiny", "tof_only", small_dataset, tmp_path / "narrow", max_steps_per_epoch=1,
                          progress=False, threads=1, cnn_channels=(8, 16, 32))
    assert tuple(narrow["model_config"]["cnn_channels"]) == (8, 16, 32)
    assert recipe_command("tof_only", narrow).endswith(" --cnn-channels 8 16 32 --ship")
    first_summary = json.loads(first.with_suffix(".train.json").read_text())
    assert first_summary["recipe"]["stage"] == 1 and recipe_command("tof_only", first_summary) is None
    assert s["init"] == str(first) and s["init_from"]["epochs_run"] == 1  # the lineage the model card lists
    assert s["train_config"]["window"] == 32 and s["train_config"]["loss"]["horizons_p"] == (4, 8)
    assert s["model_config"]["geometry"] == "range_flow_gated"
    mtime = first.stat().st_mtime_ns
    again = train_recipe("tiny", "tof_only", small_dataset, tmp_path, max_steps_per_epoch=1, progress=False,
                         threads=1)
    assert first.stat().st_mtime_ns == mtime  # complete stages are not trained again
    assert again["best_path"] == s["best_path"] and again["epochs_run"] == 1


def test_an_imu_only_variant_keeps_its_own_geometry(small_dataset, tmp_path, tiny_recipe):
    s = train_recipe("tiny", "imu_only", small_dataset, tmp_path, max_steps_per_epoch=1, progress=False, threads=1)
    assert s["model_config"]["geometry"] == "none"


def test_the_cli_trains_the_view_encoder_widths_it_is_given_and_refuses_a_zero_width(small_dataset, tmp_path,
                                                                                   capsys):
    assert main(["train-estimator", "--data", str(small_dataset), "--variant", "tof_only", "--epochs", "1",
                 "--max-steps-per-epoch", "1", "--threads", "1", "--cnn-channels", "8", "16", "24",
                 "--out", str(tmp_path / "ok")]) == 0
    s = json.loads((tmp_path / "ok" / "tof_only" / "train_summary.json").read_text())
    assert tuple(s["model_config"]["cnn_channels"]) == (8, 16, 24)
    capsys.readouterr()
    assert main(["train-estimator", "--data", str(small_dataset), "--cnn-channels", "8", "0", "24",
                 "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert "--cnn-channels" in err and "Traceback" not in err


def test_a_recipe_with_an_option_it_sets_is_refused(small_dataset, tmp_path, capsys):
    assert main(["train-estimator", "--data", str(small_dataset), "--recipe", "flight", "--window", "96",
                 "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "drop --window" in err and "Traceback" not in err
    assert not any(tmp_path.iterdir())


def test_an_unknown_recipe_is_refused(small_dataset, tmp_path):
    with pytest.raises(ValueError, match="unknown recipe"):
        train_recipe("nope", "tio_former", small_dataset, tmp_path)
    with pytest.raises(ValueError, match="has no stage"):
        Recipe("empty", ())
    assert json.dumps([r.name for r in recipes.RECIPES.values()]) == '["paper", "flight"]'


def test_other_seeds_of_a_variant_give_its_mean_and_spread_in_the_table_and_the_card(small_dataset, tmp_path,
                                                                                   tiny_recipe, capsys):
    ckpt = tmp_path / "ckpts"
    for seed in (0, 1):
        train_recipe("tiny", "naive", small_dataset, tmp_path / f"seed{seed}", seed=seed, max_steps_per_epoch=1,
                     progress=False, threads=1, ship_to=ckpt if seed == 0 else None)
    other = tmp_path / "seed1" / "stage2" / "naive" / "best.pt"
    out = tmp_path / "eval"
    base = ["eval-estimator", "--data", str(small_dataset), "--checkpoints", str(ckpt), "--out", str(out)]
    assert main([*base, "--model-card", "--seed-checkpoints", f"naive={other}"]) == 0
    spread = json.loads((out / "results.json").read_text())["seeds"]["naive"]
    rows = spread["rows"]
    assert [r["seed"] for r in rows] == [0, 1] and spread["n"] == 2
    shipped = next(r for r in json.loads((out / "results.json").read_text())["rows"]
                   if r["method"] == VARIANTS["naive"].label)
    assert rows[0]["ate_p"] == shipped["ate_p"] and rows[0]["ate_p"] != rows[1]["ate_p"]
    ates = np.array([r["ate_p"] for r in rows])
    assert spread["mean"]["ate_p"] == pytest.approx(ates.mean()) and spread["std"]["ate_p"] == pytest.approx(ates.std(ddof=1))
    assert "naive over 2 seeds: ATE_p" in capsys.readouterr().out
    card = (ckpt / "MODEL_CARD.md").read_text()
    assert "| **naive, mean +- std (2 seeds)** |" in card
    assert f"--recipe tiny --variant naive --data {small_dataset} --seed 1 --out {tmp_path / 'seed1'}" in card
    assert f"tio-gym eval-estimator --data {small_dataset} --model-card --seed-checkpoints naive={other}" in card
    # The shipped seed again, another architecture, a malformed option: one clear line each.
    wide = tmp_path / "wide"
    train_recipe("tiny", "naive", small_dataset, wide, seed=2, max_steps_per_epoch=1, progress=False, threads=1,
                 cnn_channels=(8, 16, 32))
    for item, message in ((f"naive={tmp_path / 'seed0' / 'stage2' / 'naive' / 'best.pt'}", "seed 0 is already"),
                          (f"naive={wide / 'stage2' / 'naive' / 'best.pt'}", "not naive's architecture"),
                          (str(other), "expected VARIANT=PATH"), (f"concat={other}", "not among the evaluated")):
        capsys.readouterr()
        assert main([*base, "--seed-checkpoints", item]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err

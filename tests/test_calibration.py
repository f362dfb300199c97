"""The realism calibration report on a small flight-preset dataset and untrained small models (plumbing:
the ratios, the sensitivity set with one term off, the markdown page)."""

import json

import pytest

from envs.realism import sim_config
from estimator.checkpoint import save_checkpoint
from estimator.model import TIOFormer, TIOFormerConfig
from tio_gym.calibration import calibrate, split_folder
from tio_gym.collect import collect, plan_jobs
from tio_gym.dataset import read_attrs

SMALL = dict(d_model=32, cnn_channels=(8, 8, 8), imu_channels=(8, 8, 8), view_ff=32, temporal_ff=32, head_hidden=32)


@pytest.fixture(scope="module")
def flight_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("calib")
    jobs = plan_jobs("empty_room", "circle", 1, seed=3, duration_s=25.0)
    collect(jobs, root / "paper-flight", sim_config("flight"), progress=False)
    ckpt = root / "ckpt"
    ckpt.mkdir()
    for name, inputs in (("tio_former", "tof_imu"), ("imu_only", "imu_only"), ("tof_only", "tof_only")):
        save_checkpoint(ckpt / f"{name}.pt", TIOFormer(TIOFormerConfig(inputs=inputs, **SMALL)).eval())
    return root, jobs


def test_report_gives_ratios_beside_the_paper_and_a_sensitivity_row_per_term(flight_dataset, tmp_path):
    root, jobs = flight_dataset
    report = calibrate(root / "ckpt", root / "paper-flight", terms=("air",), workers=1, out_dir=tmp_path,
                       progress=False, jobs=jobs)
    rows = {r["variant"]: r for r in report["rows"]}
    assert set(rows) == {"tio_former", "imu_only", "tof_only"}
    assert rows["tio_former"]["ratio"] == pytest.approx(1.0)
    assert rows["imu_only"]["paper_ratio"] == pytest.approx(0.816 / 0.118)
    assert rows["tof_only"]["target"] == (1.1, 1.6)
    # The ATE's share of the endpoint error: the paper's Table I figures against this run's segments.
    for r in rows.values():
        assert r["ate_p_aligned"] <= r["ate_p"] + 1e-12 and r["endpoint_share_aligned"] <= r["endpoint_share"] + 1e-12
        assert r["endpoint_share"] == pytest.approx(r["ate_p"] / (r["edr_pct"] / 100 * report["mean_segment_m"]))
    assert rows["tio_former"]["paper_endpoint_share"] == pytest.approx(0.118 / (0.0718 * report["mean_segment_m"]))
    assert 4.0 <= report["mean_segment_m"] <= 7.0
    (row,) = report["sensitivity"]
    assert row["term"] == "air" and row["ratio"]["tio_former"] == pytest.approx(1.0)
    assert report["command"].endswith(" --realism flight --terms air")  # the subset, so the command re-makes the page
    air_off = split_folder(root / "paper-flight", "flight-air")
    config = read_attrs(next(air_off.glob("*.h5")))["config"]
    assert config["realism"] == "flight-air" and config["air"]["speed_std_mps"] == 0.0
    page = (tmp_path / "realism.md").read_text()
    assert "| air |" in page and "x TIO-Former" in page and "## Which ATE the paper reports" in page
    assert json.loads((tmp_path / "calibration.json").read_text())["realism"] == "flight"


def test_unknown_term_is_rejected(flight_dataset, tmp_path):
    root, jobs = flight_dataset
    with pytest.raises(ValueError, match="unknown realism term 'gremlins'"):
        calibrate(root / "ckpt", root / "paper-flight", terms=("gremlins",), out_dir=tmp_path, progress=False)


def test_a_rerun_into_the_same_folder_evaluates_only_what_is_missing(flight_dataset, tmp_path, monkeypatch):
    import tio_gym.calibration as calibration

    root, jobs = flight_dataset
    calls = []
    real = calibration._evaluate
    monkeypatch.setattr(calibration, "_evaluate", lambda models, folder: calls.append(sorted(models)) or real(models, folder))
    first = calibrate(root / "ckpt", root / "paper-flight", terms=(), out_dir=tmp_path, progress=False, jobs=jobs)
    assert len(calls) == 3  # one evaluation per variant, each kept as it finishes
    (tmp_path / "calibration.json").unlink()
    again = calibrate(root / "ckpt", root / "paper-flight", terms=(), out_dir=tmp_path, progress=False, jobs=jobs)
    assert len(calls) == 3 and again["rows"] == first["rows"]
    (tmp_path / "evaluations.json").write_text("{not json")  # a damaged cache is evaluated again
    calibrate(root / "ckpt", root / "paper-flight", terms=(), out_dir=tmp_path, progress=False, jobs=jobs)
    assert len(calls) == 6


def test_the_page_gives_the_spread_of_a_baseline_over_the_terms_that_leave_its_inputs_alone():
    from tio_gym.calibration import markdown

    row = dict(edr_pct=5.0, ratio=1.0, ate_p_aligned=0.1, ratio_aligned=1.0, endpoint_share=0.7,
               endpoint_share_aligned=0.4, paper_endpoint_share=None, paper_ate_p=None, paper_ratio=None, target=None)
    rows = [dict(row, variant="tio_former", ate_p=0.2), dict(row, variant="imu_only", ate_p=0.9)]
    sens = [{"term": t, "ate_p": {"tio_former": 0.2, "imu_only": a}, "ratio": {"tio_former": 1.0, "imu_only": a / 0.2}}
            for t, a in (("detection", 0.85), ("timing", 0.95), ("air", 0.6))]
    page = markdown({"realism": "flight", "date": "d", "machine": "m", "command": "c", "mean_segment_m": 5.5,
                     "rows": rows, "sensitivity": sens})
    assert "imu_only 0.850-0.950 m over 2 such terms" in page  # air reaches the IMU: not in the spread


def test_the_page_sets_the_imu_only_drift_beside_the_papers_inertial_learners():
    from tio_gym.calibration import markdown

    row = dict(ratio_aligned=1.0, endpoint_share=0.7, endpoint_share_aligned=0.4, paper_endpoint_share=None,
               paper_ate_p=None, paper_ratio=None, target=None)
    rows = [dict(row, variant="tio_former", ate_p=0.2, ate_p_aligned=0.1, edr_pct=5.0, ratio=1.0),
            dict(row, variant="imu_only", ate_p=0.8, ate_p_aligned=0.3, edr_pct=20.0, ratio=4.0, ratio_aligned=3.0)]
    page = markdown({"realism": "flight", "date": "d", "machine": "m", "command": "c", "mean_segment_m": 5.5,
                     "rows": rows, "sensitivity": []})
    assert "| imu_only, here | 0.800 (0.300 aligned) | 20.00 | 4.00 (3.00 aligned) | 4.00 |" in page
    assert f"| AirIO, paper | 0.351 | 24.49 | {0.351 / 0.118:.2f} | {24.49 / 7.18:.2f} |" in page
    assert f"| IMU-only ablation, paper | 0.816 | 39.48 | {0.816 / 0.118:.2f} | {39.48 / 7.18:.2f} |" in page

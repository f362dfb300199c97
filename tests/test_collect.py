"""The collection harness and the dataset format: round trip, resume, splits, inspect, bad input."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from envs.simulation import SimConfig, Simulation
from policies.trajectories import PAPER_MEAN_SPEED_MPS, make_trajectory
from tio_gym.cli import main
from tio_gym.collect import (AGILE_TRAJECTORY, CURVED_TRAJECTORY, PAPER_SCENES, agile_jobs, collect, curved_jobs,
                             plan_jobs)
from tio_gym.dataset import (
    DatasetError, assign_splits, read_manifest, read_sequence, split_files, write_sequence,
)

DURATION_S = 10.0  # s per test flight: 151 frames, 2,014 IMU samples


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ds")
    jobs = plan_jobs("empty_room", "random", 3, seed=5, duration_s=DURATION_S)
    summary = collect(jobs, out, SimConfig(), workers=1, progress=False)
    assert summary["written"] == 3 and not summary["failed"]
    return out


def _datasets(path: Path) -> dict:
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
        out["attrs"] = dict(f.attrs)
    return out


def test_a_written_file_reads_back_bit_for_bit(dataset, tmp_path):
    path = next(dataset.glob("*.h5"))
    rec = read_sequence(path)
    assert rec.range_mm.dtype == np.uint16 and rec.status.dtype == np.uint8 and rec.frame_imu.dtype == np.float32
    assert rec.range_mm.shape == (int(DURATION_S * 15) + 1, 6, 8, 8)
    copy = write_sequence(tmp_path / "copy.h5", rec)
    again = read_sequence(copy)
    for name in ("frame_t", "range_mm", "status", "frame_imu", "frame_pos", "frame_quat", "frame_vel",
                 "imu_t", "imu_gyro", "imu_acc", "gt_pos", "gt_quat", "gt_vel", "gt_omega"):
        a, b = getattr(rec, name), getattr(again, name)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), name
    assert again.attrs == rec.attrs


def test_file_follows_the_design_schema(dataset):
    path = next(dataset.glob("*.h5"))
    with h5py.File(path, "r") as f:
        assert f.attrs["schema"] == "tio-gym/sequence" and f.attrs["version"] == 1
        assert f.attrs["view_order"] == "front,right,back,down,left,up" and f.attrs["status_convention"] == "paper"
        assert f.attrs["tof_hz"] == 15 and f.attrs["imu_hz"] == 200
        config = json.loads(f.attrs["config"])
        assert config["imu"]["gyro_noise_density"] == pytest.approx(2.44e-4)
        assert set(np.unique(f["frames/status"][()])) <= {0, 4, 10, 255}
        assert np.all(f["frames/range_mm"][()][f["frames/status"][()] == 255] == 0)
        n = len(f["imu/t"])
        for key in ("imu/gyro", "imu/acc", "gt/pos", "gt/quat", "gt/vel", "gt/omega"):
            assert len(f[key]) == n
        np.testing.assert_allclose(np.diff(f["frames/t"][()]), 1 / 15, atol=1e-12)


def test_resuming_an_interrupted_collection_yields_the_same_files(dataset, tmp_path):
    jobs = plan_jobs("empty_room", "random", 3, seed=5, duration_s=DURATION_S)
    # An interruption: one flight complete, one left as a temporary file, one not started.
    collect(jobs[:1], tmp_path, SimConfig(), progress=False)
    (tmp_path / (jobs[1].file + ".tmp")).write_bytes(b"half a file")
    summary = collect(jobs, tmp_path, SimConfig(), progress=False)
    assert summary["skipped"] == 1 and summary["written"] == 2
    assert not list(tmp_path.glob("*.tmp"))
    for job in jobs:
        a, b = _datasets(dataset / job.file), _datasets(tmp_path / job.file)
        assert a.keys() == b.keys()
        for k in a:
            if k == "attrs":
                assert {kk: str(v) for kk, v in a[k].items()} == {kk: str(v) for kk, v in b[k].items()}
            else:
                assert a[k].tobytes() == b[k].tobytes(), (job.file, k)
    assert read_manifest(tmp_path) == read_manifest(dataset)


def test_a_truncated_file_is_redone_on_resume(dataset, tmp_path):
    jobs = plan_jobs("empty_room", "random", 1, seed=5, duration_s=DURATION_S)
    src = dataset / jobs[0].file
    (tmp_path / jobs[0].file).write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    with pytest.raises(DatasetError, match="truncated|unreadable|not a readable"):
        read_sequence(tmp_path / jobs[0].file)
    summary = collect(jobs, tmp_path, SimConfig(), progress=False)
    assert summary["written"] == 1
    assert read_sequence(tmp_path / jobs[0].file).range_mm.tobytes() == read_sequence(src).range_mm.tobytes()


def test_splits_send_canonical_paths_to_test_and_random_flights_70_15_15():
    entries = [{"file": f"r{i:02d}", "scene": "office", "trajectory": "random"} for i in range(20)]
    entries += [{"file": f"c{i}", "scene": "office", "trajectory": k} for i, k in
                enumerate(["circle", "figure_eight", "square", "line"])]
    out = assign_splits(entries, seed=0)
    splits = [e["split"] for e in out if e["trajectory"] == "random"]
    assert (splits.count("train"), splits.count("val"), splits.count("test")) == (14, 3, 3)
    assert all(e["split"] == "test" for e in out if e["trajectory"] != "random")
    assert assign_splits(entries, seed=0) == out


def test_manifest_lists_every_file_with_its_length(dataset):
    entries = read_manifest(dataset)
    assert sorted(e["file"] for e in entries) == sorted(p.name for p in dataset.glob("*.h5"))
    for e in entries:
        rec = read_sequence(dataset / e["file"])
        assert e["duration_s"] == pytest.approx(DURATION_S)
        assert e["length_m"] == pytest.approx(rec.length_m, abs=1e-5)
    assert split_files(dataset, "train")


def test_inspect_prints_a_summary_and_writes_a_png(dataset, tmp_path, capsys):
    assert main(["inspect", str(next(dataset.glob("*.h5"))), "--out", str(tmp_path), "--json"]) == 0
    summary = json.loads((tmp_path / "inspect.json").read_text())
    assert summary["frames"] == int(DURATION_S * 15) + 1
    assert set(summary["valid_fraction"]) == {"front", "right", "back", "down", "left", "up"}
    assert sum(summary["status_histogram"].values()) == summary["frames"] * 384
    assert Path(summary["plot"]).stat().st_size > 10_000
    assert main(["inspect", str(dataset), "--out", str(tmp_path)]) == 0


def test_agile_preset_flies_random_paths_at_twice_the_paper_pace():
    jobs = agile_jobs(0)
    assert len(jobs) == 100 and {j.trajectory for j in jobs} == {"random"}
    assert sorted({j.scene for j in jobs}) == sorted(PAPER_SCENES) and len({j.file for j in jobs}) == 100
    for scene in PAPER_SCENES:
        job = next(j for j in jobs if j.scene == scene)
        with Simulation(job.scene, job.seed, SimConfig()) as sim:
            traj = make_trajectory(job.trajectory, sim.scene, np.random.default_rng([job.seed, 0]),
                                   duration_s=job.duration_s, **job.trajectory_params)
        s = traj.sample(np.arange(0.0, traj.duration_s, 0.02))
        speed = np.linalg.norm(s.vel, axis=1)
        assert speed.max() <= AGILE_TRAJECTORY["v_max"] + 1e-6
        assert speed.mean() > 2 * PAPER_MEAN_SPEED_MPS, scene
        assert np.abs(s.yaw_rate).max() <= AGILE_TRAJECTORY["yaw_rate_max"] + 1e-6


def test_curved_preset_flies_random_paths_with_arc_legs():
    jobs = curved_jobs(0)
    assert len(jobs) == 100 and {j.trajectory for j in jobs} == {"random"}
    assert sorted({j.scene for j in jobs}) == sorted(PAPER_SCENES) and len({j.file for j in jobs}) == 100
    assert all(j.trajectory_params == CURVED_TRAJECTORY for j in jobs) and CURVED_TRAJECTORY["arc_prob"] > 0
    job = next(j for j in jobs if j.scene == "office")
    with Simulation(job.scene, job.seed, SimConfig()) as sim:
        traj = make_trajectory(job.trajectory, sim.scene, np.random.default_rng([job.seed, 0]),
                               duration_s=job.duration_s, **job.trajectory_params)
    assert traj.params["n_arcs"] >= 1 and traj.params["arc_prob"] == CURVED_TRAJECTORY["arc_prob"]


@pytest.mark.parametrize("argv, message", [
    (["collect", "--preset", "agile", "--scene", "office"], "--preset agile fixes the scenes"),
    (["collect", "--scene", "moon", "--trajectory", "random"], "argument --scene: invalid choice: 'moon'"),
    (["collect", "--scene", "office", "--trajectory", "zigzag"], "argument --trajectory: invalid choice: 'zigzag'"),
    (["collect", "--scene", "office", "--trajectory", "random", "--duration", "-3"], "duration_s must be positive"),
])
def test_collect_rejects_bad_input_with_one_line(argv, message, tmp_path, capsys):
    assert main(argv + ["--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and err.count("\n") == 1


def test_collect_reports_an_unwritable_output_folder(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert main(["collect", "--scene", "empty_room", "--trajectory", "random", "--out", str(blocker / "x")]) == 2
    assert "not writable" in capsys.readouterr().err


@pytest.mark.parametrize("content", [b"", b"\x89HDF\r\n\x1a\n garbage", None])
def test_inspect_rejects_truncated_or_foreign_files(content, tmp_path, capsys):
    path = tmp_path / "bad.h5"
    if content is None:
        with h5py.File(path, "w") as f:
            f.attrs["schema"] = "someone-else/v3"
    else:
        path.write_bytes(content)
    assert main(["inspect", str(path), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "bad.h5" in err and "Traceback" not in err


def test_collecting_one_split_flies_the_flights_a_full_collection_puts_there(tmp_path):
    from tio_gym.dataset import assign_splits, read_manifest

    jobs = plan_jobs("empty_room", "random", 7, 0, 10.0)
    planned = assign_splits([{"file": j.file, "scene": j.scene, "trajectory": j.trajectory} for j in jobs])
    want = sorted(e["file"] for e in planned if e["split"] == "test")
    summary = collect(jobs, tmp_path, workers=1, progress=False, only_split="test")
    assert summary["files"] == len(want) == 1
    rows = read_manifest(tmp_path)
    assert [r["file"] for r in rows] == want and all(r["split"] == "test" for r in rows)
    with pytest.raises(ValueError, match="only_split"):
        collect(jobs, tmp_path, workers=1, progress=False, only_split="holdout")


def test_collecting_another_split_into_the_folder_keeps_the_splits_already_there(tmp_path):
    from tio_gym.dataset import assign_splits, read_manifest

    jobs = plan_jobs("empty_room", "random", 7, 0, 10.0)
    planned = assign_splits([{"file": j.file, "scene": j.scene, "trajectory": j.trajectory} for j in jobs])
    by_split = {s: sorted(e["file"] for e in planned if e["split"] == s) for s in ("val", "test")}
    collect(jobs, tmp_path, workers=1, progress=False, only_split="test")
    collect(jobs, tmp_path, workers=1, progress=False, only_split="val")
    rows = {r["file"]: r["split"] for r in read_manifest(tmp_path)}
    assert rows == {**{f: "test" for f in by_split["test"]}, **{f: "val" for f in by_split["val"]}}
    with pytest.raises(ValueError, match="another simulator configuration"):
        collect(jobs, tmp_path, config=SimConfig(rest_s=1.0), workers=1, progress=False, only_split="train")

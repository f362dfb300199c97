"""`tio-gym import-bag` on ROS 1 and ROS 2 bags the tests write with rosbags from a simulated flight: the
import gives back the flight's ranges, status codes, IMU windows and poses; bad bags fail with one line."""

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

from envs.simulation import SimConfig, Simulation  # noqa: E402
from policies.trajectories import make_trajectory  # noqa: E402
from tio_gym.bags import NLINK_MSGS, nlink_typestore  # noqa: E402
from tio_gym.cli import main  # noqa: E402
from tio_gym.collect import plan_jobs, record_flight  # noqa: E402
from tio_gym.dataset import FlightRecord, imu_windows, read_manifest, read_sequence  # noqa: E402

T0_NS = 1_700_000_000 * 10**9  # the bags' clock at the flight's frame 0
IMU_LATENCY_NS = 2_000_000  # record time after the header stamp, so the two clocks differ
ODD_CODE = 7  # a sensor status outside the default table: read as no target


def ns(t: float) -> int:
    return T0_NS + int(round(t * 1e9))


def _header(store, t: float):
    types = store.types
    stamp = types["builtin_interfaces/msg/Time"](sec=ns(t) // 10**9, nanosec=ns(t) % 10**9)
    fields = {f for f, _ in store.fielddefs["std_msgs/msg/Header"][1]}
    return types["std_msgs/msg/Header"](**({"seq": 0} if "seq" in fields else {}), stamp=stamp, frame_id="map")


def _pose(store, pos, quat):
    types = store.types
    return types["geometry_msgs/msg/Pose"](position=types["geometry_msgs/msg/Point"](*map(float, pos)),
                                           orientation=types["geometry_msgs/msg/Quaternion"](*map(float, quat)))


def write_bag(path: Path, rec: FlightRecord, ros1: bool, pose: str | None = "odometry", imu_topic: str | None =
              "/mavros/imu/data_raw", node_ids=(0, 1, 2, 3, 4, 5), imu_gap_s: tuple[float, float] | None = None,
              skip_frames=(), malformed: dict[int, str] | None = None, pose_topic: str = "/vicon/odom") -> Path:
    """A bag of a recorded flight: the cascade at each frame's record time (nodes in reverse id order, one
    pixel's status ODD_CODE), the raw IMU stream with header stamps, and the truth at the IMU times."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2

    store = nlink_typestore(ros1)
    types = store.types
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
    pixel_t, node_t = types["nlink_parser/msg/TofsenseMFrame0Pixel"], types["nlink_parser/msg/TofsenseMFrame0"]
    cascade_t = types["nlink_parser/msg/TofsenseMCascade"]
    vec, zeros9 = types["geometry_msgs/msg/Vector3"], np.zeros(9)
    msgs = []  # (record ns, topic, type, message)
    for k, t in enumerate(rec.frame_t):
        if k in skip_frames:
            continue
        nodes = []
        for v in reversed(range(6)):
            code = rec.status[k, v].reshape(-1).copy()
            if v == 0:
                code[0] = ODD_CODE
            dis = rec.range_mm[k, v].reshape(-1) * 1e-3
            pixels = [pixel_t(dis=float(d), dis_status=int(c), signal_strength=100) for d, c in zip(dis, code)]
            nodes.append(node_t(id=node_ids[v], system_time=int(t * 1e3), pixel_count=64, pixels=pixels))
        if malformed and k in malformed:
            if malformed[k] == "nodes":
                nodes = nodes[:5]
            else:
                nodes[0].pixels.pop()
        msgs.append((ns(t), "/nlink_tofsensem_cascade", "nlink_parser/msg/TofsenseMCascade", cascade_t(nodes=nodes)))
    for i, t in enumerate(rec.imu_t):
        if imu_gap_s is not None and imu_gap_s[0] < t < imu_gap_s[1]:
            continue
        if imu_topic is not None:
            g, a = rec.imu_gyro[i].astype(float), rec.imu_acc[i].astype(float)
            msg = types["sensor_msgs/msg/Imu"](
                header=_header(store, t), orientation=types["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0),
                orientation_covariance=zeros9, angular_velocity=vec(*g), angular_velocity_covariance=zeros9,
                linear_acceleration=vec(*a), linear_acceleration_covariance=zeros9)
            msgs.append((ns(t) + IMU_LATENCY_NS, imu_topic, "sensor_msgs/msg/Imu", msg))
        if pose == "odometry":
            cov = np.zeros(36)
            twist = types["geometry_msgs/msg/Twist"](linear=vec(0.0, 0.0, 0.0), angular=vec(0.0, 0.0, 0.0))
            msg = types["nav_msgs/msg/Odometry"](
                header=_header(store, t), child_frame_id="base_link",
                pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(store, rec.gt_pos[i], rec.gt_quat[i]),
                                                                   covariance=cov),
                twist=types["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov))
            msgs.append((ns(t) + 3_000_000, pose_topic, "nav_msgs/msg/Odometry", msg))
        elif pose == "pose":
            msg = types["geometry_msgs/msg/PoseStamped"](header=_header(store, t),
                                                         pose=_pose(store, rec.gt_pos[i], rec.gt_quat[i]))
            msgs.append((ns(t) + 3_000_000, pose_topic, "geometry_msgs/msg/PoseStamped", msg))
    msgs.sort(key=lambda m: m[0])
    writer = Writer1(path) if ros1 else Writer2(path, version=9)
    with writer:
        conns = {}
        for _, topic, msgtype, _ in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
        for t_ns, topic, msgtype, msg in msgs:
            writer.write(conns[topic], t_ns, serialize(msg, msgtype))
    return path


@pytest.fixture(scope="module")
def source(circle_dataset) -> Path:
    """The shared circle dataset, the flight the bags are written from."""
    return circle_dataset


@pytest.fixture(scope="module")
def rec(source) -> FlightRecord:
    return read_sequence(next(source.glob("*.h5")))


def expected_status(rec: FlightRecord) -> tuple[np.ndarray, np.ndarray]:
    """The flight's ranges and status codes as the import should give them back (the ODD_CODE pixel: no target)."""
    rng, st = rec.range_mm.copy(), rec.status.copy()
    rng[:, 0, 0, 0], st[:, 0, 0, 0] = 0, 255
    return rng, st


def test_imu_windows_of_a_recorded_stream_equal_the_simulators():
    job = plan_jobs("empty_room", "circle", 1, seed=3, duration_s=3.0)[0]
    cfg = SimConfig()
    with Simulation(job.scene, job.seed, cfg) as sim:
        traj = make_trajectory("circle", sim.scene, np.random.default_rng([3, 0]), duration_s=3.0)
        flight = record_flight(sim, traj, job, cfg, 0, 3.0)
        stream = sim.log.arrays()
    windows = imu_windows(flight.frame_t, stream["t"], stream["gyro"], stream["acc"])
    assert np.array_equal(windows, flight.frame_imu)
    with pytest.raises(ValueError, match="after frame 0's window"):
        imu_windows(flight.frame_t, stream["t"][1000:], stream["gyro"][1000:], stream["acc"][1000:])


@pytest.mark.parametrize("ros1, pose", [(True, "odometry"), (False, "pose")])
def test_import_gives_back_the_flights_ranges_status_and_poses(rec, tmp_path, ros1, pose, capsys):
    bag = write_bag(tmp_path / ("flight.bag" if ros1 else "flight"), rec, ros1, pose=pose)
    out = tmp_path / "imported"
    assert main(["import-bag", str(bag), "--pose-topic", "/vicon/odom", "--out", str(out)]) == 0
    assert "flight.h5: 226 frames, 15.0 s" in capsys.readouterr().out
    got = read_sequence(out / "flight.h5")
    rng, st = expected_status(rec)
    assert np.abs(got.range_mm.astype(int) - rng).max() <= 1  # within 1 mm
    assert np.array_equal(got.status, st)
    np.testing.assert_allclose(got.frame_t, rec.frame_t, atol=1e-9)
    # The windows of the float32 stream the bag carries: within its rounding of the simulator's float64 one.
    np.testing.assert_allclose(got.frame_imu, rec.frame_imu, rtol=0, atol=2e-6)
    # Poses at 200 Hz resampled to the frames: position linear, attitude slerp.
    np.testing.assert_allclose(got.frame_pos, rec.frame_pos, atol=1e-5)
    assert np.abs(np.abs(np.sum(got.frame_quat * rec.frame_quat, axis=1)) - 1).max() < 1e-9
    np.testing.assert_allclose(got.frame_vel, rec.frame_vel, atol=0.01)
    # The raw stream with its still start-up period (t <= 0) and the truth at its times.
    assert (got.imu_t <= 0).sum() == (rec.imu_t <= 0).sum() == 1001
    np.testing.assert_allclose(got.imu_t, rec.imu_t, atol=1e-9)
    np.testing.assert_allclose(got.gt_pos, rec.gt_pos, atol=1e-9)
    np.testing.assert_allclose(got.gt_omega, rec.gt_omega, atol=0.05)
    assert got.attrs["ground_truth"] == "/vicon/odom" and got.attrs["rest_s"] == pytest.approx(5.0)
    assert got.attrs["trajectory"] == "recorded" and got.attrs["t0_ns"] == T0_NS
    (entry,) = read_manifest(out)
    assert (entry["file"], entry["split"]) == ("flight.h5", "test")
    assert entry["length_m"] == pytest.approx(rec.length_m, rel=1e-6)


def test_eval_estimator_and_inspect_run_on_an_imported_folder(source, rec, tmp_path, capsys):
    bag = write_bag(tmp_path / "flight", rec, ros1=False, pose="pose")
    out = tmp_path / "imported"
    assert main(["import-bag", str(bag), "--pose-topic", "/vicon/odom", "--out", str(out)]) == 0
    assert main(["inspect", str(out), "--out", str(tmp_path / "inspect")]) == 0
    summary = json.loads(capsys.readouterr().out.split("\n", 2)[-1])
    assert summary["splits"] == {"train": 0, "val": 0, "test": 1}
    assert summary["first_file"]["ground_truth"] == "/vicon/odom"
    rows = {}
    for name, data in (("source", source), ("imported", out)):
        assert main(["eval-estimator", "--data", str(data), "--variants", "naive", "--out", str(tmp_path / name),
                     "--json"]) == 0
        rows[name] = {r["method"]: r for r in json.loads((tmp_path / name / "eval_estimator.json").read_text())["rows"]}
    for method in ("Naive ToF+IMU", "IMU dead reckoning"):
        assert rows["imported"][method]["num_sequences"] == 1
        assert rows["imported"][method]["ate_p"] == pytest.approx(rows["source"][method]["ate_p"], abs=0.01)


def _untrained_checkpoints(folder: Path) -> Path:
    """A small untrained cross-attention model as tio_former.pt (the sweep's plumbing, not its accuracy)."""
    import torch

    from estimator.checkpoint import save_checkpoint
    from estimator.model import TIOFormer, TIOFormerConfig
    from tio_gym.training import VARIANTS

    folder.mkdir()
    torch.manual_seed(0)
    model = VARIANTS["tio_former"].model
    cfg = TIOFormerConfig(fusion=model.fusion, inputs=model.inputs, d_model=32, cnn_channels=(8, 8, 16),
                          imu_channels=(8, 16, 16), view_ff=32, temporal_ff=48, summary_hidden=32, head_hidden=32,
                          temporal_layers=2)
    save_checkpoint(folder / "tio_former.pt", TIOFormer(cfg).eval())
    return folder


# The open-loop part of the sweep, small: one seed, one view count, one pixel ratio, no closed-loop cells.
OPEN_LOOP_SWEEP = dict(seeds=[0], view_counts=[2], view_modes=["persistent"], view_variants=["tio_former"],
                       pixel_ratios=[0.5], pixel_variants=["tio_former"], max_segments=2, closed_degradations=[],
                       attention_variant="", sensor_data=[])


def test_stress_runs_its_open_loop_part_on_an_imported_folder(source, rec, tmp_path, capsys):
    import yaml

    from tio_gym.stress import plan, stress
    from tio_gym.stress_config import StressConfig

    bag = write_bag(tmp_path / "flight", rec, ros1=False, pose="pose")
    out = tmp_path / "imported"
    assert main(["import-bag", str(bag), "--pose-topic", "/vicon/odom", "--out", str(out)]) == 0
    ckpts = _untrained_checkpoints(tmp_path / "ckpts")
    # The imported flight against the simulated one of the same path (the sensors experiment), and the
    # view attention on it.
    cfg = StressConfig(data=str(out), checkpoints=str(ckpts), **(OPEN_LOOP_SWEEP | dict(
        attention_variant="tio_former", sensor_data=[str(source)], sensor_variants=["tio_former"])))
    assert cfg.experiments == ("views", "pixels", "attention", "sensors")
    cells = plan(cfg)
    assert {c.experiment for c in cells} == {"views", "pixels", "attention", "sensors", "reference"}
    s = stress(cfg, tmp_path / "stress", progress=False)
    assert s["run"]["cells"] == len(cells) and "closed" not in s
    for exp, degradation in (("views", "view_loss=2:persistent"), ("pixels", "pixel_loss=0.5:discrete")):
        rows = s[exp]["tio_former"]["rows"]
        assert [r["degradation"] for r in rows] == ["", degradation]
        for r in rows:
            assert r["segments"] == 1 and r["ate_p"]["n"] == 1
            assert np.isfinite([r["ate_p"]["mean"], r["ate_ratio"]["mean"], r["failure_pct"]["mean"]]).all()
    assert s["reference"]["segments"] == 1 and np.isfinite(s["reference"]["ate_p"])
    seen = np.array(s["attention"]["frames"]) > 0
    assert seen.any() and np.allclose(np.array(s["attention"]["mean"])[seen].sum(axis=1), 1.0)
    sensors = s["sensors"]["tio_former"]["rows"]
    assert [r["data"] for r in sensors] == [str(out), str(source)]
    assert sensors[0]["sensor"] == "recorded (flight)" and sensors[1]["sensor"] == "datasheet"
    assert all(r["segments"] == 1 and np.isfinite([r["ate_p"], r["ate_ratio"]]).all() for r in sensors)
    assert "| recorded (flight) |" in (tmp_path / "stress" / "report.md").read_text()
    # The same through the CLI, on a sweep file over the paper preset.
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text(yaml.safe_dump(OPEN_LOOP_SWEEP))
    capsys.readouterr()
    assert main(["stress", "--config", str(sweep), "--data", str(out), "--checkpoints", str(ckpts),
                 "--out", str(tmp_path / "cli")]) == 0
    assert "lost views, tio_former: mean relative ATE increase" in capsys.readouterr().out
    assert (tmp_path / "cli" / "report.md").is_file()


def test_stress_on_an_imported_folder_fails_with_one_line_where_it_cannot_run(rec, tmp_path, capsys):
    import yaml

    sweep = tmp_path / "sweep.yaml"
    sweep.write_text(yaml.safe_dump(OPEN_LOOP_SWEEP))
    ckpts = _untrained_checkpoints(tmp_path / "ckpts")
    (tmp_path / "empty").mkdir()
    for truth in (True, False):
        bag = write_bag(tmp_path / f"flight_{truth}.bag", rec, ros1=True, pose="odometry" if truth else None)
        out = tmp_path / f"imported_{truth}"
        pose_topic = ["--pose-topic", "/vicon/odom"] if truth else []
        assert main(["import-bag", str(bag), "--out", str(out), *pose_topic]) == 0
    for data, checkpoints, message in (
        ("imported_False", ckpts, "the flight has no ground truth (imported without --pose-topic)"),
        # No checkpoint: the hint does not send training to a folder of test flights only.
        ("imported_True", tmp_path / "empty", f"train-estimator --data DATASET --variant tio_former --ship` on a "
                                              f"dataset with a train split ({tmp_path / 'imported_True'} has none)"),
    ):
        capsys.readouterr()
        assert main(["stress", "--config", str(sweep), "--data", str(tmp_path / data), "--checkpoints",
                     str(checkpoints), "--out", str(tmp_path / f"out_{data}")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err


def test_a_bag_without_truth_is_marked_and_evaluation_says_so(rec, tmp_path, capsys):
    bag = write_bag(tmp_path / "flight.bag", rec, ros1=True, pose=None)
    out = tmp_path / "imported"
    assert main(["import-bag", str(bag), "--out", str(out)]) == 0
    assert "truth none" in capsys.readouterr().out
    assert read_sequence(out / "flight.h5").attrs["ground_truth"] == "none"
    assert main(["eval-estimator", "--data", str(out), "--variants", "naive", "--out", str(tmp_path / "ev")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no ground truth" in err and "--pose-topic" in err


def test_malformed_cascades_are_dropped_and_counted(rec, tmp_path, capsys):
    bag = write_bag(tmp_path / "flight.bag", rec, ros1=True, node_ids=(20, 21, 22, 23, 24, 25),
                    malformed={50: "nodes", 90: "pixels"})
    out = tmp_path / "imported"
    assert main(["import-bag", str(bag), "--views", "20,21,22,23,24,25", "--pose-topic", "/vicon/odom",
                 "--out", str(out)]) == 0
    assert "224 frames" in capsys.readouterr().out
    got = read_sequence(out / "flight.h5")
    assert got.attrs["config"]["dropped_cascades"] == {"node_count": 1, "node_ids": 0, "pixel_count": 1}
    keep = np.setdiff1d(np.arange(len(rec.frame_t)), [50, 90])
    np.testing.assert_allclose(got.frame_t, rec.frame_t[keep], atol=1e-9)
    assert np.array_equal(got.range_mm, expected_status(rec)[0][keep])
    # The default node ids do not match: every cascade dropped, and the error says why.
    assert main(["import-bag", str(bag), "--out", str(tmp_path / "none")]) == 2
    assert "1 for node count, 225 for node ids" in capsys.readouterr().err


@pytest.mark.parametrize("case, message", [
    ("no_imu", "no IMU topic '/mavros/imu/data_raw'; the bag has /nlink_tofsensem_cascade, /vicon/odom"),
    ("imu_type", "IMU topic '/mavros/imu/data_raw' carries nav_msgs/Odometry, expected sensor_msgs/Imu"),
    ("no_pose", "no pose topic '/mocap'"),
    ("truncated", "unreadable or truncated bag"),
    ("imu_gap", "a gap of 0.080 s in the IMU topic '/mavros/imu/data_raw' at t = 3.000 s"),
    ("tof_gap", "in the ToF topic '/nlink_tofsensem_cascade' at t = 2.000 s (frame 0 at 0 s), over the 3 frame "
                "periods allowed"),
])
def test_a_bad_bag_fails_with_one_line_and_writes_nothing(rec, tmp_path, capsys, case, message):
    path = tmp_path / "flight.bag"
    pose_topic = "/vicon/odom"
    if case == "no_imu":
        write_bag(path, rec, ros1=True, imu_topic=None)
    elif case == "imu_type":  # odometry where the IMU should be
        write_bag(path, rec, ros1=True, imu_topic=None, pose_topic="/mavros/imu/data_raw")
        pose_topic = None
    elif case == "no_pose":
        write_bag(path, rec, ros1=True)
        pose_topic = "/mocap"
    elif case == "truncated":
        write_bag(path, rec, ros1=True)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif case == "imu_gap":
        write_bag(path, rec, ros1=True, imu_gap_s=(3.0, 3.08))
    else:
        write_bag(path, rec, ros1=True, skip_frames=range(31, 35))
    argv = ["import-bag", str(path)]
    if pose_topic is not None:
        argv += ["--pose-topic", pose_topic]
    out = tmp_path / "imported"
    assert main(argv + ["--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("tio-gym import-bag: error: ") and str(path) in err
    assert message in err, err
    assert not out.exists() or not any(out.iterdir())


def test_the_nlink_definitions_register_with_both_ros_versions():
    for ros1 in (True, False):
        store = nlink_typestore(ros1)
        assert set(NLINK_MSGS) <= set(store.fielddefs)


def _views_yaml(path: Path, entries: dict) -> Path:
    import yaml

    path.write_text(yaml.safe_dump({"views": entries}))
    return path


# Node ids in another order than the design's, the front sensor yawed 2 deg to the left and the down one moved.
YAWED = [float(np.cos(np.radians(2.0))), float(np.sin(np.radians(2.0))), 0.0]
MOUNTING = {"front": {"id": 5, "boresight": YAWED, "position_m": [0.02, 0.0, 0.0]}, "right": {"id": 3},
            "back": {"id": 1}, "down": {"id": 0, "position_m": [0.0, 0.01, -0.03]}, "left": {"id": 2}, "up": {"id": 4}}


def test_the_view_ids_and_extrinsics_come_from_a_yaml_and_are_recorded(rec, tmp_path, capsys):
    bag = write_bag(tmp_path / "flight.bag", rec, ros1=True, node_ids=(5, 3, 1, 0, 2, 4))
    spec = _views_yaml(tmp_path / "tofsense.yaml", MOUNTING)
    out = tmp_path / "imported"
    assert main(["import-bag", str(bag), "--extrinsics", str(spec), "--pose-topic", "/vicon/odom",
                 "--out", str(out)]) == 0
    assert "up to 2.00 deg and 14.1 mm from docs/design.md section 4's mounting" in capsys.readouterr().out
    got = read_sequence(out / "flight.h5")
    assert np.array_equal(got.range_mm, expected_status(rec)[0])  # each node's grid in its view
    config = got.attrs["config"]
    assert [config["extrinsics"][v]["id"] for v in ("front", "right", "back", "down", "left", "up")] == [5, 3, 1, 0, 2, 4]
    assert config["extrinsics"]["front"]["boresight"] == YAWED and config["extrinsics"]["front"]["up"] == [0, 0, 1]
    assert config["extrinsics"]["down"]["position_m"] == [0.0, 0.01, -0.03]
    assert config["extrinsics"]["right"] == {"id": 3, "position_m": [0.0, -0.02, 0.0], "boresight": [0, -1, 0],
                                             "up": [0, 0, 1]}  # the design's mounting where the file gives none
    assert config["extrinsics_file"] == str(spec)
    assert config["extrinsics_deviation"]["max_angle_deg"] == pytest.approx(2.0, abs=1e-9)
    assert config["extrinsics_deviation"]["max_position_m"] == pytest.approx(np.hypot(0.01, 0.01), abs=1e-12)


def test_without_a_file_the_design_mounting_is_recorded(rec, tmp_path, capsys):
    bag = write_bag(tmp_path / "flight.bag", rec, ros1=True, pose=None)
    assert main(["import-bag", str(bag), "--out", str(tmp_path / "imported")]) == 0
    assert "extrinsics" not in capsys.readouterr().out
    config = read_sequence(tmp_path / "imported" / "flight.h5").attrs["config"]
    assert config["extrinsics"]["down"] == {"id": 3, "position_m": [0.0, 0.0, -0.02], "boresight": [0, 0, -1],
                                            "up": [1, 0, 0]}
    assert config["extrinsics_file"] is None and config["extrinsics_deviation"] == {"max_angle_deg": 0.0,
                                                                                    "max_position_m": 0.0}


@pytest.mark.parametrize("case, message", [
    ("missing_view", "views missing up (expected each of front,right,back,down,left,up)"),
    ("unknown_view", "views unknown side"),
    ("unknown_key", "view back: expected a mapping of id, position_m, boresight, up, got ['yaw']"),
    ("not_unit", "view front: SensorExtrinsic.boresight=[2.0, 0.0, 0.0]: expected a unit vector, its length is 2"),
    ("not_perpendicular", "view left: SensorExtrinsic boresight [0.0, 1.0, 0.0] and up [0.0, 1.0, 0.0] are not "
                          "perpendicular"),
    ("millimetres", "view down: SensorExtrinsic.position_m=[0.0, 0.0, -20.0]: more than 0.5 m from the body origin"),
    ("not_a_vector", "view up: SensorExtrinsic.position_m='high': expected three finite numbers"),
    ("some_ids", "ids given for 1 of the 6 views"),
    ("same_ids", "the views' ids [5, 5, 1, 0, 2, 4] are not distinct"),
    ("bad_id", "view front: id=300, expected a node id 0-255"),
    ("views_disagree", "--views 0,1,2,3,4,5 and the ids of"),
    ("not_yaml", "not YAML"),
    ("no_file", "no such extrinsics file"),
])
def test_a_bad_extrinsics_file_fails_with_one_line_and_writes_nothing(rec, tmp_path, capsys, case, message):
    bag = write_bag(tmp_path / "flight.bag", rec, ros1=True, pose=None)
    entries = {k: dict(v) for k, v in MOUNTING.items()}
    argv = []
    if case == "missing_view":
        del entries["up"]
    elif case == "unknown_view":
        entries["side"] = {}
    elif case == "unknown_key":
        entries["back"]["yaw"] = 0.1
    elif case == "not_unit":
        entries["front"]["boresight"] = [2.0, 0.0, 0.0]
    elif case == "not_perpendicular":
        entries["left"]["up"] = [0.0, 1.0, 0.0]
    elif case == "millimetres":
        entries["down"]["position_m"] = [0.0, 0.0, -20.0]
    elif case == "not_a_vector":
        entries["up"]["position_m"] = "high"
    elif case == "some_ids":
        entries = {k: ({"id": 7} if k == "front" else {}) for k in MOUNTING}
    elif case == "same_ids":
        entries["right"]["id"] = 5
    elif case == "bad_id":
        entries["front"]["id"] = 300
    elif case == "views_disagree":
        argv = ["--views", "0,1,2,3,4,5"]
    spec = _views_yaml(tmp_path / "tofsense.yaml", entries)
    if case == "not_yaml":
        spec.write_text("views: {front: [unclosed\n")
    elif case == "no_file":
        spec = tmp_path / "absent.yaml"
    out = tmp_path / "imported"
    assert main(["import-bag", str(bag), "--extrinsics", str(spec), "--out", str(out)] + argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("tio-gym import-bag: error: "), err
    assert str(spec) in err and message in err, err
    assert not out.exists()

"""`tio-gym import-bag`: real flights recorded as ROS 1 or ROS 2 bags, into the dataset format of docs/design.md
section 6, one sequence file per bag plus the manifest.

The bags are read with the `rosbags` library (no ROS install; the optional extra ``tio-gym[bag]``), imported
only when a bag is read. Three streams, topic names defaulting to those of the public odom_dataset the
paper's rig recorded:

- **ToF**: ``nlink_parser/TofsenseMCascade`` (the TOFSense-M driver's cascade, definitions in NLINK_MSGS,
  registered with the bag's typestore when the bag carries none), default ``/nlink_tofsensem_cascade``. The
  message has no header: a frame's time is the bag's record time. Nodes are sorted by id and mapped to the
  views by ``BagImportConfig.views``; a cascade with other than six nodes, other node ids, or a node with
  other than 64 pixels is dropped and counted. Pixel k of a node is zone (k // 8, k % 8), row-major as
  docs/design.md section 4 stores it. Each sensor's extrinsic (its origin, boresight and image up in the body
  frame, :class:`SensorExtrinsic`; default docs/design.md section 4's mounting) and the node id of each view can
  come from a YAML file (:func:`read_views_file`, ``import-bag --extrinsics FILE``); they are recorded in the
  file's ``config`` with their deviation from the design's mounting, not applied: the ranges stay each sensor's
  depth along its own boresight, as the sensor gives them, and the shipped estimator assumes the design's
  mounting. Ranges go from metres to uint16 millimetres; status codes go through
  ``BagImportConfig.status_table`` (default: 0, 4 and 10 kept, the paper reading the TOFSense-M's codes as
  the VL53L5CX's), and any other code becomes 255 with range 0, as does a non-finite range.
- **IMU**: ``sensor_msgs/Imu``, default ``/mavros/imu/data_raw``, timed by its header stamp (or the record
  time, ``stamps="record"``). Each frame's 8x6 window is the stream resampled as docs/design.md section 5 fixes
  (tio_gym.dataset.imu_windows). The samples of the ``rest_s`` before frame 0 are kept as the at-rest
  stream (``imu/*`` with t <= 0, time zero at frame 0) when they show the drone still; otherwise only
  those frame 0's window needs are kept and the ``rest_s`` attribute is 0.
- **Truth** (optional): ``nav_msgs/Odometry`` or ``geometry_msgs/PoseStamped`` on ``pose_topic``, resampled
  to the frame and IMU times: position linearly, attitude by slerp; velocity (world) and body rates from
  the differences of consecutive poses, linearly. IMU samples of the still period before the first pose
  get the first pose at rest. Without a pose topic the file's ``ground_truth`` attribute is ``"none"``,
  its poses are the origin at rest, and evaluation refuses it (tio_gym.training.load_split).

Frames are kept where the IMU (and truth) streams cover them. A missing topic, a message type other than the
expected, an unreadable or truncated bag, or a gap in a stream (IMU and truth: ``max_imu_gap_s`` /
``max_pose_gap_s``; ToF: frames more than ``max_tof_gap_frames`` periods apart) raises :class:`BagError`
naming it. Every bag is read and converted before any file is written, and each file goes to a temporary
name first: a failed import writes nothing.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from envs.tof import GRID, STATUS_NO_TARGET, VIEW_BORESIGHT, VIEW_NAMES, VIEW_UP, ToFConfig
from estimator.constants import GRAVITY_MPS2
from estimator.rotations import quat_conjugate, quat_multiply, quat_slerp, quat_to_rotvec
from tio_gym import __version__
from tio_gym.dataset import (
    MANIFEST, VIEW_ORDER, FlightRecord, imu_windows, manifest_entry, read_manifest, write_manifest, write_sequence,
)

# The TOFSense-M cascade messages of the nlink_parser ROS driver (its msg/ folder), as ROS .msg text.
NLINK_MSGS = {
    "nlink_parser/msg/TofsenseMFrame0Pixel": "float32 dis\nuint8 dis_status\nuint16 signal_strength\n",
    "nlink_parser/msg/TofsenseMFrame0": "uint8 id\nuint32 system_time\nuint8 pixel_count\n"
                                        "TofsenseMFrame0Pixel[] pixels\n",
    "nlink_parser/msg/TofsenseMCascade": "TofsenseMFrame0[] nodes\n",
}
TOF_TYPE = "nlink_parser/msg/TofsenseMCascade"
IMU_TYPE = "sensor_msgs/msg/Imu"
POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped")
NUM_NODES, NUM_PIXELS = len(VIEW_NAMES), GRID * GRID  # a cascade: one node per view, one pixel per zone
NO_TARGET = STATUS_NO_TARGET  # docs/design.md section 4: no target, range 0
TRAJECTORY = "recorded"  # the trajectory attribute of an imported flight


class BagError(ValueError):
    """A bag cannot be imported: missing, unreadable, a topic absent or of another type, or a stream gap."""


# A direction given as a unit vector may be off unit length, and a boresight off perpendicular to its image up, by
# this much: direction cosines written to 3-4 decimals (engineering estimate).
UNIT_TOL = 1e-3
# The farthest a sensor's origin may sit from the body origin [m]: a nano-UAV's sensors sit within centimetres of
# its centre (the design's 0.02 m), so a larger value is a unit slip such as millimetres (engineering estimate).
MAX_SENSOR_OFFSET_M = 0.5


def _vector3(value: Any, what: str) -> tuple[float, float, float]:
    """Three finite floats, or ValueError naming `what`."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 3 or not all(
            isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v)
            for v in value):
        raise ValueError(f"{what}={value!r}: expected three finite numbers")
    return tuple(float(v) for v in value)  # type: ignore[return-value]


@dataclass(frozen=True)
class SensorExtrinsic:
    """One ToF sensor's mounting in the body frame (FLU, docs/design.md section 3): its origin and its boresight
    b and image up u (docs/design.md section 4's b and u; image right r = b x u)."""

    position_m: tuple[float, float, float]  # m, the sensor's origin in the body frame
    boresight: tuple[float, float, float]  # unit vector b, body frame
    up: tuple[float, float, float]  # unit vector u, body frame, perpendicular to b

    def __post_init__(self) -> None:
        for name in ("position_m", "boresight", "up"):
            object.__setattr__(self, name, _vector3(getattr(self, name), f"SensorExtrinsic.{name}"))
        if np.linalg.norm(self.position_m) > MAX_SENSOR_OFFSET_M:
            raise ValueError(f"SensorExtrinsic.position_m={list(self.position_m)}: more than {MAX_SENSOR_OFFSET_M} m "
                             "from the body origin; positions are in metres")
        for name in ("boresight", "up"):
            norm = float(np.linalg.norm(getattr(self, name)))
            if abs(norm - 1.0) > UNIT_TOL:
                raise ValueError(f"SensorExtrinsic.{name}={list(getattr(self, name))}: expected a unit vector, "
                                 f"its length is {norm:.4g}")
        dot = float(np.dot(self.boresight, self.up))
        if abs(dot) > UNIT_TOL:
            raise ValueError(f"SensorExtrinsic boresight {list(self.boresight)} and up {list(self.up)} are not "
                             f"perpendicular (b . u = {dot:.4g})")


def design_extrinsics() -> tuple[SensorExtrinsic, ...]:
    """docs/design.md section 4's mounting of the six views, in its view order: each sensor on its boresight,
    envs.tof.ToFConfig.mount_offset_m from the body origin."""
    offset = ToFConfig.mount_offset_m
    return tuple(SensorExtrinsic(tuple(offset * b), tuple(b), tuple(u)) for b, u in zip(VIEW_BORESIGHT, VIEW_UP))


def extrinsics_deviation(extrinsics: Sequence[SensorExtrinsic]) -> dict[str, float]:
    """How far a mounting is from the design's (design_extrinsics): the largest angle between a view's boresight
    or image up and the design's [deg], and the largest distance between a sensor's origin and the design's [m]."""
    angle, dist = 0.0, 0.0
    for got, want in zip(extrinsics, design_extrinsics()):
        for a, b in ((got.boresight, want.boresight), (got.up, want.up)):
            cos = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
            angle = max(angle, math.degrees(math.acos(min(1.0, max(-1.0, cos)))))
        dist = max(dist, float(np.linalg.norm(np.subtract(got.position_m, want.position_m))))
    return {"max_angle_deg": angle, "max_position_m": dist}


VIEW_ENTRY_KEYS = ("id", "position_m", "boresight", "up")


def read_views_file(path: str | os.PathLike) -> tuple[tuple[int, ...] | None, tuple[SensorExtrinsic, ...]]:
    """The node id of each view and each sensor's extrinsic from a YAML file, in docs/design.md section 4's view
    order. The file holds a mapping ``views`` with one entry per view name (front, right, back, down, left, up),
    each a mapping of ``id`` (the cascade's node id), ``position_m`` (the sensor's origin in the body frame, m),
    ``boresight`` and ``up`` (unit vectors in the body frame); a key left out takes the design's value for that
    view (design_extrinsics), and the ids are given for every view or none (then None: ``--views`` or the
    default). ValueError naming the file and the entry for anything else."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such extrinsics file")
    try:
        raw = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not YAML ({type(e).__name__})") from None
    if not isinstance(raw, dict) or set(raw) != {"views"} or not isinstance(raw["views"], dict):
        raise ValueError(f"{path}: expected one mapping 'views' of the view names ({VIEW_ORDER}) to their id, "
                         "position_m, boresight and up")
    views = raw["views"]
    unknown = [str(k) for k in views if k not in VIEW_NAMES]
    missing = [v for v in VIEW_NAMES if v not in views]
    if unknown or missing:
        raise ValueError(f"{path}: views " + "; ".join(
            ([f"unknown {', '.join(unknown)}"] if unknown else []) + ([f"missing {', '.join(missing)}"] if missing
                                                                      else []))
            + f" (expected each of {VIEW_ORDER})")
    ids, extrinsics = [], []
    for name, design in zip(VIEW_NAMES, design_extrinsics()):
        entry = views[name]
        if not isinstance(entry, dict) or not set(entry) <= set(VIEW_ENTRY_KEYS):
            bad = sorted(set(entry) - set(VIEW_ENTRY_KEYS)) if isinstance(entry, dict) else entry
            raise ValueError(f"{path}: view {name}: expected a mapping of {', '.join(VIEW_ENTRY_KEYS)}, got {bad!r}")
        if "id" in entry:
            node = entry["id"]
            if isinstance(node, bool) or not isinstance(node, int) or not 0 <= node <= 255:
                raise ValueError(f"{path}: view {name}: id={node!r}, expected a node id 0-255")
            ids.append(node)
        try:
            extrinsics.append(SensorExtrinsic(entry.get("position_m", design.position_m),
                                              entry.get("boresight", design.boresight), entry.get("up", design.up)))
        except ValueError as e:
            raise ValueError(f"{path}: view {name}: {e}") from None
    if ids and len(ids) != NUM_NODES:
        raise ValueError(f"{path}: ids given for {len(ids)} of the {NUM_NODES} views; give an id for every view or "
                         "for none")
    if ids and len(set(ids)) != NUM_NODES:
        raise ValueError(f"{path}: the views' ids {ids} are not distinct")
    return (tuple(ids) if ids else None), tuple(extrinsics)


def resolve_views(views: Sequence[int] | None, extrinsics_file: str | os.PathLike | None
                  ) -> dict[str, Any]:
    """BagImportConfig's ``views``, ``extrinsics`` and ``extrinsics_file`` from ``--views`` (None: not given) and
    ``--extrinsics`` (read_views_file; None: the design's mounting); ValueError when both give ids that differ."""
    fields: dict[str, Any] = {}
    if extrinsics_file is not None:
        file_ids, extrinsics = read_views_file(extrinsics_file)
        if views is not None and file_ids is not None and tuple(views) != file_ids:
            raise ValueError(f"--views {','.join(map(str, views))} and the ids of {extrinsics_file} "
                             f"({','.join(map(str, file_ids))}) differ; give the ids in one place")
        views = views if views is not None else file_ids
        fields.update(extrinsics=extrinsics, extrinsics_file=str(extrinsics_file))
    if views is not None:
        fields["views"] = tuple(views)
    return fields


@dataclass(frozen=True)
class BagImportConfig:
    """What `import-bag` reads from a bag and how it turns it into a sequence file."""

    tof_topic: str = "/nlink_tofsensem_cascade"
    imu_topic: str = "/mavros/imu/data_raw"
    pose_topic: str | None = None  # nav_msgs/Odometry or geometry_msgs/PoseStamped; None: no truth
    # Node id of each view, in docs/design.md section 4's order (front, right, back, down, left, up).
    views: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
    # Each view's sensor mounting in the body frame, in the same order (recorded, not applied: module docstring).
    extrinsics: tuple[SensorExtrinsic, ...] = field(default_factory=design_extrinsics)
    extrinsics_file: str | None = None  # the YAML file the ids and extrinsics came from (read_views_file), or None
    # Sensor status code -> the paper's convention (docs/design.md section 4); any other code -> 255, range 0.
    status_table: tuple[tuple[int, int], ...] = ((0, 0), (4, 4), (10, 10))
    stamps: str = "header"  # IMU and pose times: "header" (the message's stamp) or "record" (the bag's)
    tof_hz: int = 15  # Hz, the ToF frame rate (docs/design.md section 3); frame 0's window opens 1/tof_hz before it
    max_imu_gap_s: float = 0.05  # s, the largest gap between IMU samples (10 periods at 200 Hz)
    max_pose_gap_s: float = 0.1  # s, the largest gap between poses
    max_tof_gap_frames: float = 3.0  # frame periods, the largest spacing of consecutive kept frames
    rest_s: float = 5.0  # s of IMU before frame 0 kept as the at-rest stream (SimConfig.rest_s's default)
    # The drone counts as still over that period when every axis's standard deviation and the mean specific
    # force's distance from g stay under these. Chosen well above the BMI088's white noise at 200 Hz
    # (0.0035 rad/s, 0.024 m/s^2, envs/imu.py) and well below a hand-held or flying drone's motion.
    still_gyro_std: float = 0.05  # rad/s
    still_acc_std: float = 0.2  # m/s^2
    still_gravity_tol: float = 0.3  # m/s^2
    scene: str = "recorded"  # the scene attribute and manifest scene
    split: str = "test"  # the manifest split of the imported flights

    def __post_init__(self) -> None:
        if len(self.views) != NUM_NODES or len(set(self.views)) != NUM_NODES \
                or not all(isinstance(v, int) and 0 <= v <= 255 for v in self.views):
            raise ValueError(f"views={self.views!r}: expected {NUM_NODES} distinct node ids 0-255, one per view "
                             f"({VIEW_ORDER})")
        if len(self.extrinsics) != NUM_NODES or not all(isinstance(e, SensorExtrinsic) for e in self.extrinsics):
            raise ValueError(f"extrinsics: expected {NUM_NODES} SensorExtrinsic, one per view ({VIEW_ORDER})")
        codes = [c for c, _ in self.status_table]
        if len(set(codes)) != len(codes) or not all(0 <= c <= 255 and 0 <= m <= 255 for c, m in self.status_table):
            raise ValueError(f"status_table={self.status_table!r}: expected distinct sensor codes 0-255 mapped to "
                             "codes 0-255")
        if self.stamps not in ("header", "record"):
            raise ValueError(f"stamps={self.stamps!r}: expected 'header' or 'record'")
        for name in ("max_imu_gap_s", "max_pose_gap_s", "max_tof_gap_frames", "tof_hz", "still_gyro_std",
                     "still_acc_std", "still_gravity_tol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}={v!r}: expected a positive number")
        if not (math.isfinite(self.rest_s) and self.rest_s >= 0):
            raise ValueError(f"rest_s={self.rest_s!r}: expected seconds >= 0")
        if self.split not in ("train", "val", "test"):
            raise ValueError(f"split={self.split!r}: expected train, val or test")
        topics = [self.tof_topic, self.imu_topic] + ([] if self.pose_topic is None else [self.pose_topic])
        if not all(topics) or len(set(topics)) != len(topics):
            raise ValueError(f"ToF, IMU and pose topics must be distinct, non-empty names; got {topics}")

    def status_lut(self) -> np.ndarray:
        """(256,) uint8: the project's code of each sensor code."""
        lut = np.full(256, NO_TARGET, dtype=np.uint8)
        for code, mapped in self.status_table:
            lut[code] = mapped
        return lut


@dataclass
class BagStreams:
    """The raw streams of one bag: times in ns of the bag's clock, arrays in SI units (ranges in mm)."""

    tof_ns: np.ndarray  # (T,) int64
    range_mm: np.ndarray  # (T, 6, 8, 8) uint16
    status: np.ndarray  # (T, 6, 8, 8) uint8
    imu_ns: np.ndarray  # (N,) int64
    gyro: np.ndarray  # (N, 3) rad/s
    acc: np.ndarray  # (N, 3) m/s^2
    pose_ns: np.ndarray | None = None  # (P,) int64
    pose_pos: np.ndarray | None = None  # (P, 3) m
    pose_quat: np.ndarray | None = None  # (P, 4) x y z w
    pose_type: str | None = None
    dropped: dict[str, int] = field(default_factory=dict)  # cascades dropped, per reason
    format: str = ""  # "ros1" or "ros2"


def _short(msgtype: str) -> str:
    return msgtype.replace("/msg/", "/")


def nlink_typestore(ros1: bool) -> Any:
    """A rosbags typestore of ROS 1 Noetic's or ROS 2 Humble's standard messages plus NLINK_MSGS."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in NLINK_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _sorted_unique(ns: np.ndarray, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """Time-ordered samples, the later of two with the same time dropped."""
    order = np.argsort(ns, kind="stable")
    ns = ns[order]
    keep = np.concatenate([[True], np.diff(ns) > 0]) if len(ns) else np.zeros(0, bool)
    return (ns[keep],) + tuple(a[order][keep] for a in arrays)


def read_bag(path: str | os.PathLike, config: BagImportConfig) -> BagStreams:
    """The ToF, IMU and (if configured) pose streams of one ROS 1 (``.bag``) or ROS 2 (folder) bag.

    Raises BagError for a missing or unreadable bag, an absent topic, a topic of another message type, or
    a topic without messages."""
    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such bag (a ROS 1 .bag file or a ROS 2 bag folder)")
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:
        raise BagError("reading bags needs the rosbags package: pip install 'tio-gym[bag]'") from None
    ros1 = path.suffix == ".bag"
    fallback = nlink_typestore(ros1)
    lut = config.status_lut()
    wanted = {config.tof_topic: "ToF", config.imu_topic: "IMU"}
    if config.pose_topic is not None:
        wanted[config.pose_topic] = "pose"
    expected = {"ToF": (TOF_TYPE,), "IMU": (IMU_TYPE,), "pose": POSE_TYPES}
    tof_ns, ranges, status, imu_ns, imu, pose_ns, pose = [], [], [], [], [], [], []
    dropped = {"node_count": 0, "node_ids": 0, "pixel_count": 0}
    views = np.array(config.views)
    want_ids = sorted(config.views)
    pose_type = None
    try:
        with AnyReader([path], default_typestore=fallback) as reader:
            topics = reader.topics
            conns = {}
            for topic, role in wanted.items():
                if topic not in topics:
                    raise BagError(f"{path}: no {role} topic {topic!r}; the bag has "
                                   f"{', '.join(sorted(topics)) or 'no topics'}")
                msgtype = topics[topic].msgtype
                if msgtype not in expected[role]:
                    raise BagError(f"{path}: {role} topic {topic!r} carries {_short(str(msgtype))}, expected "
                                   f"{' or '.join(_short(t) for t in expected[role])}")
                if topics[topic].msgcount == 0:
                    raise BagError(f"{path}: {role} topic {topic!r} has no messages")
                conns[topic] = [c for c in reader.connections if c.topic == topic]
            pose_type = None if config.pose_topic is None else topics[config.pose_topic].msgtype
            known = reader.typestore.fielddefs

            def decode(raw: bytes, msgtype: str) -> Any:
                if msgtype in known:
                    return reader.deserialize(raw, msgtype)
                return fallback.deserialize_ros1(raw, msgtype) if ros1 else fallback.deserialize_cdr(raw, msgtype)

            for conn, rec_ns, raw in reader.messages(connections=[c for cs in conns.values() for c in cs]):
                msg = decode(raw, conn.msgtype)
                role = wanted[conn.topic]
                if role == "ToF":
                    nodes = sorted(msg.nodes, key=lambda n: n.id)
                    if len(nodes) != NUM_NODES:
                        dropped["node_count"] += 1
                        continue
                    if [int(n.id) for n in nodes] != want_ids:
                        dropped["node_ids"] += 1
                        continue
                    if any(len(n.pixels) != NUM_PIXELS for n in nodes):
                        dropped["pixel_count"] += 1
                        continue
                    by_id = {int(n.id): n for n in nodes}
                    dis = np.array([[p.dis for p in by_id[int(v)].pixels] for v in views], dtype=np.float64)
                    code = np.array([[p.dis_status for p in by_id[int(v)].pixels] for v in views], dtype=np.uint8)
                    st = lut[code]
                    st[~np.isfinite(dis)] = NO_TARGET
                    mm = np.clip(np.rint(np.nan_to_num(dis, nan=0.0, posinf=0.0, neginf=0.0) * 1e3), 0, 65535)
                    mm[st == NO_TARGET] = 0
                    tof_ns.append(rec_ns)
                    ranges.append(mm.astype(np.uint16).reshape(NUM_NODES, GRID, GRID))
                    status.append(st.reshape(NUM_NODES, GRID, GRID))
                elif role == "IMU":
                    w, a = msg.angular_velocity, msg.linear_acceleration
                    imu_ns.append(_stamp_ns(msg.header.stamp) if config.stamps == "header" else rec_ns)
                    imu.append((w.x, w.y, w.z, a.x, a.y, a.z))
                else:
                    p = msg.pose.pose if conn.msgtype == POSE_TYPES[0] else msg.pose
                    pose_ns.append(_stamp_ns(msg.header.stamp) if config.stamps == "header" else rec_ns)
                    pose.append((p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.y,
                                 p.orientation.z, p.orientation.w))
    except BagError:
        raise
    except Exception as e:  # rosbags' reader, storage and deserialisation errors differ by format
        raise BagError(f"{path}: unreadable or truncated bag ({type(e).__name__}: {e})") from None
    if not tof_ns:
        raise BagError(f"{path}: no usable ToF cascade on {config.tof_topic!r} (dropped: {_dropped_text(dropped)}; "
                       f"node ids expected {want_ids}, --views)")
    t_ns, rng_mm, st = _sorted_unique(np.array(tof_ns, np.int64), np.stack(ranges), np.stack(status))
    i_ns, imu_arr = _sorted_unique(np.array(imu_ns, np.int64), np.array(imu, np.float64))
    out = BagStreams(tof_ns=t_ns, range_mm=rng_mm, status=st, imu_ns=i_ns, gyro=imu_arr[:, :3], acc=imu_arr[:, 3:],
                     dropped=dropped, format="ros1" if ros1 else "ros2")
    if config.pose_topic is not None:
        p_ns, pose_arr = _sorted_unique(np.array(pose_ns, np.int64), np.array(pose, np.float64))
        quat = pose_arr[:, 3:]
        norm = np.linalg.norm(quat, axis=1)
        if not (np.isfinite(pose_arr).all() and (np.abs(norm - 1.0) < 1e-3).all()):
            raise BagError(f"{path}: pose topic {config.pose_topic!r} holds non-finite positions or non-unit "
                           "quaternions")
        out.pose_ns, out.pose_pos, out.pose_quat, out.pose_type = p_ns, pose_arr[:, :3], quat / norm[:, None], pose_type
    if not np.isfinite(imu_arr).all():
        raise BagError(f"{path}: IMU topic {config.imu_topic!r} holds non-finite samples")
    return out


def _dropped_text(dropped: dict[str, int]) -> str:
    return ", ".join(f"{n} for {k.replace('_', ' ')}" for k, n in dropped.items() if n) or "none"


def resample_poses(t: np.ndarray, pose_t: np.ndarray, pos: np.ndarray, quat: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Poses at times t [s] from a pose stream (times (P,) [s], positions (P, 3) [m], x y z w quaternions
    (P, 4)): position linear, attitude slerp, world velocity [m/s] and body rates [rad/s] from the differences
    of consecutive poses (each at the middle of its interval), linear. Times outside the stream hold its first
    or last pose, at rest. Returns pos (n, 3), quat (n, 4), vel (n, 3), omega (n, 3)."""
    t = np.asarray(t, dtype=np.float64)
    out_pos = np.stack([np.interp(t, pose_t, pos[:, c]) for c in range(3)], axis=1)
    k = np.clip(np.searchsorted(pose_t, t, side="right") - 1, 0, len(pose_t) - 2)
    s = np.clip((t - pose_t[k]) / (pose_t[k + 1] - pose_t[k]), 0.0, 1.0)
    out_quat = quat_slerp(quat[k], quat[k + 1], s)
    dt = np.diff(pose_t)
    mid = 0.5 * (pose_t[1:] + pose_t[:-1])
    vel_mid = np.diff(pos, axis=0) / dt[:, None]
    omega_mid = quat_to_rotvec(quat_multiply(quat_conjugate(quat[:-1]), quat[1:])) / dt[:, None]
    inside = (t >= pose_t[0]) & (t <= pose_t[-1])
    vel = np.stack([np.interp(t, mid, vel_mid[:, c]) for c in range(3)], axis=1) * inside[:, None]
    omega = np.stack([np.interp(t, mid, omega_mid[:, c]) for c in range(3)], axis=1) * inside[:, None]
    return out_pos, out_quat, vel, omega


def _check_gaps(path: Path, what: str, t: np.ndarray, limit_s: float, limit_text: str) -> None:
    """BagError naming the largest gap of times t [s] (frame 0 at 0) when it exceeds limit_s."""
    if len(t) < 2:
        return
    dt = np.diff(t)
    k = int(np.argmax(dt))
    if dt[k] > limit_s:
        raise BagError(f"{path}: a gap of {dt[k]:.3f} s in the {what} at t = {t[k]:.3f} s (frame 0 at 0 s), "
                       f"over the {limit_text} allowed")


def _still(samples: np.ndarray, config: BagImportConfig) -> bool:
    """Whether IMU samples (n, 6) show the drone at rest (BagImportConfig's still_* bounds)."""
    if len(samples) < 2:
        return False
    std = samples.std(axis=0)
    g = float(np.linalg.norm(samples[:, 3:].mean(axis=0)))
    return bool((std[:3] < config.still_gyro_std).all() and (std[3:] < config.still_acc_std).all()
                and abs(g - GRAVITY_MPS2) < config.still_gravity_tol)


def to_record(streams: BagStreams, config: BagImportConfig, path: str | os.PathLike) -> FlightRecord:
    """The sequence file's record of one bag's streams (module docstring); raises BagError for stream gaps
    or when no two frames are covered by the IMU (and truth)."""
    path = Path(path)
    period = 1.0 / config.tof_hz
    # Which frames the streams cover, on the bag's integer nanosecond clock.
    tof_ns, imu_ns = streams.tof_ns, streams.imu_ns
    ok = (tof_ns - round(1e9 * period) >= imu_ns[0]) & (tof_ns <= imu_ns[-1] + round(1e9 * config.max_imu_gap_s))
    covered = "the IMU covers"
    if streams.pose_ns is not None:
        if len(streams.pose_ns) < 2:
            raise BagError(f"{path}: pose topic {config.pose_topic!r} has a single pose")
        ok &= (tof_ns >= streams.pose_ns[0]) & (tof_ns <= streams.pose_ns[-1])
        covered = "the IMU and the poses cover"
    idx = np.flatnonzero(ok)
    if len(idx) < 2:
        raise BagError(f"{path}: {len(idx)} of {len(tof_ns)} ToF frames lie where {covered} them; "
                       "at least 2 are needed")
    first, last = int(idx[0]), int(idx[-1])
    t0 = int(streams.tof_ns[first])
    frame_t = (streams.tof_ns[first:last + 1] - t0) * 1e-9
    _check_gaps(path, f"ToF topic {config.tof_topic!r}", frame_t, config.max_tof_gap_frames * period,
                f"{config.max_tof_gap_frames:g} frame periods")
    imu_t = (streams.imu_ns - t0) * 1e-9
    samples = np.concatenate([streams.gyro, streams.acc], axis=1)
    # The at-rest stream when the drone was still, else only what frame 0's window needs.
    rest = (imu_t >= -config.rest_s - 1e-9) & (imu_t <= 1e-9)
    still = config.rest_s > 0 and _still(samples[rest], config)
    need = int(np.searchsorted(imu_t, -period + 1e-12, side="right")) - 1  # the sample opening frame 0's window
    start = min(need, int(np.flatnonzero(rest)[0])) if still else need
    stop = int(np.searchsorted(imu_t, frame_t[-1] + 1e-12, side="right"))
    imu_t, samples = imu_t[start:stop], samples[start:stop]
    _check_gaps(path, f"IMU topic {config.imu_topic!r}", np.append(imu_t, frame_t[-1]), config.max_imu_gap_s,
                f"{config.max_imu_gap_s:g} s")
    try:
        frame_imu = imu_windows(frame_t, imu_t, samples[:, :3], samples[:, 3:], period)
    except ValueError as e:
        raise BagError(f"{path}: {e}") from None
    if streams.pose_ns is not None:
        pose_t = (streams.pose_ns - t0) * 1e-9
        lo = int(np.searchsorted(pose_t, frame_t[0], side="right")) - 1
        hi = int(np.searchsorted(pose_t, frame_t[-1], side="left")) + 1
        _check_gaps(path, f"pose topic {config.pose_topic!r}", pose_t[lo:hi], config.max_pose_gap_s,
                    f"{config.max_pose_gap_s:g} s")
        f_pos, f_quat, f_vel, _ = resample_poses(frame_t, pose_t, streams.pose_pos, streams.pose_quat)
        g_pos, g_quat, g_vel, g_omega = resample_poses(imu_t, pose_t, streams.pose_pos, streams.pose_quat)
        truth = str(config.pose_topic)
    else:
        zeros_t, zeros_n = np.zeros((len(frame_t), 3)), np.zeros((len(imu_t), 3))
        ident_t, ident_n = np.tile([0.0, 0.0, 0.0, 1.0], (len(frame_t), 1)), np.tile([0.0, 0.0, 0.0, 1.0], (len(imu_t), 1))
        f_pos, f_quat, f_vel = zeros_t, ident_t, zeros_t
        g_pos, g_quat, g_vel, g_omega = zeros_n, ident_n, zeros_n, zeros_n
        truth = "none"
    imu_hz = 1.0 / float(np.median(np.diff(imu_t))) if len(imu_t) > 1 else float("nan")
    attrs = {
        "scene": config.scene, "scene_params": {"bag": path.name}, "trajectory": TRAJECTORY, "seed": 0,
        "config": {"import": _jsonable({k: v for k, v in dataclasses.asdict(config).items() if k != "extrinsics"}), "bag": str(path), "format": streams.format,
                   "pose_type": streams.pose_type, "dropped_cascades": streams.dropped,
                   "frames_outside_streams": int(len(tof_ns) - (last - first + 1)),
                   "extrinsics": {name: {"id": int(node), **_jsonable(dataclasses.asdict(e))}
                                  for name, node, e in zip(VIEW_NAMES, config.views, config.extrinsics)},
                   "extrinsics_file": config.extrinsics_file,
                   "extrinsics_deviation": extrinsics_deviation(config.extrinsics)},
        "status_convention": "paper", "view_order": VIEW_ORDER, "tof_hz": config.tof_hz,
        "imu_hz": round(imu_hz, 3), "producer": f"tio-gym {__version__}", "ground_truth": truth,
        "rest_s": float(-imu_t[0]) if still else 0.0, "t0_ns": t0,
    }
    rec = FlightRecord(
        frame_t=frame_t, range_mm=streams.range_mm[first:last + 1], status=streams.status[first:last + 1],
        frame_imu=frame_imu, frame_pos=f_pos, frame_quat=f_quat, frame_vel=f_vel,
        imu_t=imu_t, imu_gyro=samples[:, :3].astype(np.float32), imu_acc=samples[:, 3:].astype(np.float32),
        gt_pos=g_pos, gt_quat=g_quat, gt_vel=g_vel, gt_omega=g_omega, attrs=attrs)
    rec.attrs["duration_s"] = rec.duration_s
    rec.attrs["length_m"] = rec.length_m
    return rec


def _jsonable(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    return d


def sequence_name(path: str | os.PathLike) -> str:
    """The sequence file a bag becomes: its name without the .bag suffix, plus .h5."""
    p = Path(path)
    return (p.stem if p.suffix == ".bag" else p.name) + ".h5"


def import_bags(paths: Sequence[str | os.PathLike], out_dir: str | os.PathLike,
                config: BagImportConfig | None = None) -> dict[str, Any]:
    """Import each bag into ``out_dir/<bag name>.h5`` and list it in the folder's manifest (entries of other
    files already there are kept). Every bag is converted before the first file is written.

    Returns a summary: ``files`` (per bag: file, frames, duration_s, length_m, imu_samples, rest_s,
    ground_truth, dropped cascades) and ``out``."""
    config = config or BagImportConfig()
    if not paths:
        raise BagError("import-bag needs at least one bag")
    names = [sequence_name(p) for p in paths]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise BagError(f"bags {', '.join(str(p) for p, n in zip(paths, names) if n in dup)} would all become "
                       f"{', '.join(dup)}; rename one")
    records = [to_record(read_bag(p, config), config, p) for p in paths]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    entries = read_manifest(out) if (out / MANIFEST).is_file() else []
    entries = [e for e in entries if e["file"] not in names]
    files = []
    for name, rec in zip(names, records):
        write_sequence(out / name, rec)
        entries.append({**manifest_entry(name, rec), "split": config.split, "split_fixed": True})
        files.append({"file": name, "frames": len(rec.frame_t), "duration_s": rec.duration_s,
                      "length_m": rec.length_m, "imu_samples": len(rec.imu_t), "rest_s": rec.attrs["rest_s"],
                      "ground_truth": rec.attrs["ground_truth"],
                      "dropped_cascades": rec.attrs["config"]["dropped_cascades"]})
    deviation = extrinsics_deviation(config.extrinsics)
    write_manifest(out, entries)
    return {"files": files, "out": str(out), "extrinsics_file": config.extrinsics_file,
            "extrinsics_deviation": deviation}

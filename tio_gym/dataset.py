"""The dataset format of docs/design.md section 6: one HDF5 file per flight, plus manifest.json.

Files are written to a temporary name in the same folder and renamed when complete, so an
interrupted collection leaves only whole files. Readers validate the schema and shapes and raise
`DatasetError` naming the file and the problem.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import h5py
import numpy as np

from estimator.constants import FRAME_DT_S


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes, hex."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


SCHEMA = "tio-gym/sequence"
VERSION = 1
VIEW_ORDER = "front,right,back,down,left,up"
MANIFEST = "manifest.json"
SPLITS = ("train", "val", "test")
CANONICAL = ("circle", "figure_eight", "square", "line")
# gzip level 4 after byte shuffling: ~3-6x smaller on ToF grids and smooth float streams at a few
# ms per flight-second to write (measured in `make bench`).
_COMPRESSION = {"compression": "gzip", "compression_opts": 4, "shuffle": True}


class DatasetError(ValueError):
    """A sequence file or dataset folder is missing, truncated, foreign or inconsistent."""


@dataclass
class FlightRecord:
    """Everything one flight produces, in the units and shapes of docs/design.md section 6."""

    frame_t: np.ndarray  # (T,) s
    range_mm: np.ndarray  # (T,6,8,8) uint16
    status: np.ndarray  # (T,6,8,8) uint8
    frame_imu: np.ndarray  # (T,8,6) float32
    frame_pos: np.ndarray  # (T,3) m
    frame_quat: np.ndarray  # (T,4) xyzw
    frame_vel: np.ndarray  # (T,3) m/s
    imu_t: np.ndarray  # (N,) s
    imu_gyro: np.ndarray  # (N,3) rad/s
    imu_acc: np.ndarray  # (N,3) m/s^2
    gt_pos: np.ndarray  # (N,3) m
    gt_quat: np.ndarray  # (N,4)
    gt_vel: np.ndarray  # (N,3) m/s
    gt_omega: np.ndarray  # (N,3) rad/s, body frame
    view_t: np.ndarray | None = None  # (T,6) s, only when views are staggered
    attrs: dict[str, Any] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return float(self.frame_t[-1] - self.frame_t[0]) if len(self.frame_t) > 1 else 0.0

    @property
    def length_m(self) -> float:
        return path_length(self.frame_pos)


_FRAME_KEYS = {
    "frames/t": ("frame_t", np.float64, ()),
    "frames/range_mm": ("range_mm", np.uint16, (6, 8, 8)),
    "frames/status": ("status", np.uint8, (6, 8, 8)),
    "frames/imu": ("frame_imu", np.float32, (8, 6)),
    "frames/pos": ("frame_pos", np.float64, (3,)),
    "frames/quat": ("frame_quat", np.float64, (4,)),
    "frames/vel": ("frame_vel", np.float64, (3,)),
}
_STREAM_KEYS = {
    "imu/t": ("imu_t", np.float64, ()),
    "imu/gyro": ("imu_gyro", np.float32, (3,)),
    "imu/acc": ("imu_acc", np.float32, (3,)),
    "gt/t": ("imu_t", np.float64, ()),
    "gt/pos": ("gt_pos", np.float64, (3,)),
    "gt/quat": ("gt_quat", np.float64, (4,)),
    "gt/vel": ("gt_vel", np.float64, (3,)),
    "gt/omega": ("gt_omega", np.float64, (3,)),
}
_REQUIRED_ATTRS = ("schema", "version", "scene", "scene_params", "trajectory", "seed", "config",
                   "status_convention", "view_order", "tof_hz", "imu_hz", "producer")


def imu_windows(frame_t: np.ndarray, imu_t: np.ndarray, gyro: np.ndarray, acc: np.ndarray,
                first_period_s: float = FRAME_DT_S) -> np.ndarray:
    """The `frames/imu` windows (T, 8, 6) float32 of a raw IMU stream, as docs/design.md section 5 fixes them: the
    samples (gx, gy, gz [rad/s], ax, ay, az [m/s^2]) linearly interpolated at ``linspace(tau_{t-1}, tau_t, 8)``,
    with ``tau_{-1} = tau_0 - first_period_s``.

    Only the samples at or before tau_t enter frame t's window, as a flight stack has them when the frame
    arrives: a window time after the last of them holds its value. This is the simulator's rule
    (envs.simulation.Simulation._imu_window), so the windows of a recorded stream equal the recorded ones.

    frame_t: (T,) increasing frame times [s]; imu_t: (N,) increasing sample times [s]; gyro, acc: (N, 3).
    Raises ValueError when the stream starts after a window does."""
    # The simulator's window length, imported here so that reading and writing datasets loads no physics engine.
    from envs.simulation import IMU_WINDOW

    frame_t = np.asarray(frame_t, dtype=np.float64)
    imu_t = np.asarray(imu_t, dtype=np.float64)
    samples = np.concatenate([np.asarray(gyro, dtype=np.float64), np.asarray(acc, dtype=np.float64)], axis=1)
    if samples.shape != (len(imu_t), 6):
        raise ValueError(f"IMU stream: times {imu_t.shape} and samples {samples.shape} do not match (N,), (N, 6)")
    start = np.concatenate([[frame_t[0] - first_period_s], frame_t[:-1]])
    hi = np.searchsorted(imu_t, frame_t, side="right")
    lo = np.searchsorted(imu_t, start, side="right") - 1
    late = np.flatnonzero(lo < 0)
    if len(late):
        k = int(late[0])
        raise ValueError(f"IMU stream starts at {imu_t[0]:.4f} s, after frame {k}'s window opens at {start[k]:.4f} s")
    out = np.empty((len(frame_t), IMU_WINDOW, 6), dtype=np.float32)
    for k in range(len(frame_t)):
        ts = np.linspace(start[k], frame_t[k], IMU_WINDOW)
        bt, buf = imu_t[lo[k]:hi[k]], samples[lo[k]:hi[k]]
        out[k] = np.stack([np.interp(ts, bt, buf[:, c]) for c in range(6)], axis=1)
    return out


def path_length(pos: np.ndarray) -> float:
    """Length [m] of the polyline through positions (T,3)."""
    pos = np.asarray(pos, dtype=np.float64)
    return float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum()) if len(pos) > 1 else 0.0


def _check_shapes(rec: FlightRecord) -> None:
    t_frames, n_imu = len(rec.frame_t), len(rec.imu_t)
    for table, n in ((_FRAME_KEYS, t_frames), (_STREAM_KEYS, n_imu)):
        for key, (attr, _, tail) in table.items():
            arr = np.asarray(getattr(rec, attr))
            if arr.shape != (n,) + tail:
                raise DatasetError(f"{key}: expected shape {(n,) + tail}, got {arr.shape}")
    if rec.view_t is not None and np.asarray(rec.view_t).shape != (t_frames, 6):
        raise DatasetError(f"frames/view_t: expected shape {(t_frames, 6)}, got {np.shape(rec.view_t)}")


def write_sequence(path: str | os.PathLike, rec: FlightRecord) -> Path:
    """Write one flight atomically (temporary file, then rename) and return its path."""
    path = Path(path)
    _check_shapes(rec)
    missing = [k for k in _REQUIRED_ATTRS if k not in rec.attrs and k not in ("schema", "version")]
    if missing:
        raise DatasetError(f"{path.name}: missing root attributes {missing}")
    tmp = path.with_name(path.name + ".tmp")
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["schema"] = SCHEMA
            f.attrs["version"] = VERSION
            for k, v in rec.attrs.items():
                f.attrs[k] = json.dumps(v, sort_keys=True) if isinstance(v, (dict, list)) else v
            for key, (attr, dtype, _) in {**_FRAME_KEYS, **_STREAM_KEYS}.items():
                arr = np.ascontiguousarray(getattr(rec, attr), dtype=dtype)
                f.create_dataset(key, data=arr, chunks=True if arr.ndim > 1 else None, **(
                    _COMPRESSION if arr.ndim > 1 else {}))
            if rec.view_t is not None:
                f.create_dataset("frames/view_t", data=np.asarray(rec.view_t, dtype=np.float64))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def read_attrs(path: str | os.PathLike) -> dict[str, Any]:
    """Root attributes of a sequence file, JSON fields decoded; raises DatasetError if foreign."""
    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            return _decode_attrs(path, f)
    except OSError as e:
        raise DatasetError(f"{path}: not a readable HDF5 file ({e})") from None


def _decode_attrs(path: Path, f: h5py.File) -> dict[str, Any]:
    if f.attrs.get("schema") != SCHEMA:
        raise DatasetError(f"{path}: not a tio-gym sequence (schema={f.attrs.get('schema')!r}, "
                           f"expected {SCHEMA!r})")
    if int(f.attrs.get("version", -1)) != VERSION:
        raise DatasetError(f"{path}: unsupported version {f.attrs.get('version')!r}, expected {VERSION}")
    missing = [k for k in _REQUIRED_ATTRS if k not in f.attrs]
    if missing:
        raise DatasetError(f"{path}: missing root attributes {missing}")
    out: dict[str, Any] = {}
    for k, v in f.attrs.items():
        v = v.item() if isinstance(v, np.generic) else v
        if k in ("scene_params", "config"):
            v = json.loads(v)
        out[k] = v
    return out


def read_sequence(path: str | os.PathLike) -> FlightRecord:
    """Read one flight back, bit for bit, validating schema, datasets and shapes."""
    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            attrs = _decode_attrs(path, f)
            data: dict[str, np.ndarray] = {}
            for key, (attr, dtype, _) in {**_FRAME_KEYS, **_STREAM_KEYS}.items():
                if key not in f:
                    raise DatasetError(f"{path}: dataset {key!r} is missing")
                arr = f[key][()]
                if arr.dtype != dtype:
                    raise DatasetError(f"{path}: {key} has dtype {arr.dtype}, expected {np.dtype(dtype)}")
                data[attr] = arr
            view_t = f["frames/view_t"][()] if "frames/view_t" in f else None
    except OSError as e:
        raise DatasetError(f"{path}: truncated or unreadable HDF5 file ({e})") from None
    rec = FlightRecord(view_t=view_t, attrs=attrs, **data)
    _check_shapes(rec)
    if not (np.all(np.isfinite(rec.frame_pos)) and np.all(np.isfinite(rec.frame_imu))):
        raise DatasetError(f"{path}: non-finite values in frames/pos or frames/imu")
    return rec


def assign_splits(entries: Iterable[dict[str, Any]], seed: int = 0) -> list[dict[str, Any]]:
    """Set `split` on manifest entries: canonical paths to test, random flights 70:15:15 per scene; an entry
    with ``split_fixed`` true keeps the split it comes with (imported recordings, tio_gym.bags).

    The shuffle is seeded, so the same set of flights always gets the same split.
    """
    entries = [dict(e) for e in entries]
    rng = np.random.default_rng(seed)
    by_scene: dict[str, list[dict[str, Any]]] = {}
    for e in sorted(entries, key=lambda e: e["file"]):
        if e.get("split") in SPLITS and e.get("split_fixed"):
            continue
        if e["trajectory"] in CANONICAL:
            e["split"] = "test"
        else:
            by_scene.setdefault(e["scene"], []).append(e)
    for scene in sorted(by_scene):
        group = by_scene[scene]
        order = rng.permutation(len(group))
        n_train = int(round(0.70 * len(group)))
        n_val = int(round(0.15 * len(group)))
        for rank, idx in enumerate(order):
            group[idx]["split"] = "train" if rank < n_train else ("val" if rank < n_train + n_val else "test")
    return sorted(entries, key=lambda e: e["file"])


def manifest_entry(file: str, rec_or_attrs: FlightRecord | dict[str, Any], duration_s: float | None = None,
                   length_m: float | None = None) -> dict[str, Any]:
    """One manifest row for a written flight."""
    if isinstance(rec_or_attrs, FlightRecord):
        attrs, duration_s, length_m = rec_or_attrs.attrs, rec_or_attrs.duration_s, rec_or_attrs.length_m
    else:
        attrs = rec_or_attrs
    return {"file": file, "scene": attrs["scene"], "trajectory": attrs["trajectory"],
            "seed": int(attrs["seed"]), "duration_s": round(float(duration_s), 6),
            "length_m": round(float(length_m), 6), "split": None}


def write_manifest(folder: str | os.PathLike, entries: list[dict[str, Any]], split_seed: int = 0) -> Path:
    """Assign splits and write manifest.json atomically."""
    folder = Path(folder)
    out = {"schema": "tio-gym/manifest", "version": VERSION, "split_seed": split_seed,
           "files": assign_splits(entries, split_seed)}
    tmp = folder / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(out, indent=1, sort_keys=True))
    os.replace(tmp, folder / MANIFEST)
    return folder / MANIFEST


def read_manifest(folder: str | os.PathLike) -> list[dict[str, Any]]:
    """Manifest rows of a dataset folder; raises DatasetError if absent or malformed."""
    path = Path(folder) / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{folder}: no {MANIFEST} (not a tio-gym dataset folder)")
    try:
        data = json.loads(path.read_text())
        files = data["files"]
        for e in files:
            for k in ("file", "scene", "trajectory", "seed", "duration_s", "length_m", "split"):
                if k not in e:
                    raise KeyError(k)
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise DatasetError(f"{path}: malformed manifest ({e})") from None
    return files


def split_files(folder: str | os.PathLike, split: str) -> list[Path]:
    """Paths of the dataset's files in one split; raises DatasetError if the split is empty."""
    if split not in SPLITS:
        raise DatasetError(f"unknown split {split!r}; expected one of {SPLITS}")
    files = [Path(folder) / e["file"] for e in read_manifest(folder) if e["split"] == split]
    if not files:
        raise DatasetError(f"{folder}: the dataset has no {split!r} split")
    return files

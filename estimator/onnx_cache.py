"""The on-disk cache of exported ONNX step graphs: an estimator env exports its graph once, then loads it.

    session = onnx_session(model, batch_size=8)   # estimator.export's graph with frame=True, 1 thread

(estimator.runtimes.OnnxStep runs it as a ModelStep.)

Each graph is stored under a key, the SHA-256 of everything the exported graph depends on:
- the model: its config (TIOFormerConfig.to_dict; ``imu_calibration`` changes the graph, not the weights) and
  every state_dict tensor's name, dtype, shape and bytes (`weights_sha256`), so that a model trained further,
  or loaded from another checkpoint, gets its own entry;
- the export settings: batch size, ``frame``, opset, ``dynamic_batch``;
- the versions of torch (the exporter), onnx and onnxruntime;
- the source of the estimator package (`source_sha256`): the graph is traced from estimator.step.frame_step
  and the model's code, so an edit there changes the graph while the weights stay the same.

Folder: ``$TIO_GYM_CACHE/onnx`` when TIO_GYM_CACHE is set, else ``$XDG_CACHE_HOME/tio-gym/onnx``, else
``~/.cache/tio-gym/onnx`` (the XDG base directory specification's default). A graph's file is
``<key>-<first 16 hex digits of the SHA-256 of its bytes>.onnx``, a plain ONNX file.

Several processes may build estimator envs at once (vector env workers, a collection's workers): each export is
written to a temporary file in the folder and renamed into place (os.replace, atomic within one file system),
so a reader sees either no file or a whole one; two processes that miss together both export, and the last
rename wins. A file whose bytes do not hash to its name, or that onnxruntime cannot load, is deleted and the
graph exported again. A folder that cannot be written to costs an export per session (with a warning), no error.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from .export import OPSET, export_onnx
from .model import TIOFormer

if TYPE_CHECKING:
    import onnxruntime

CACHE_ENV = "TIO_GYM_CACHE"
# Bumped when the file layout or the key's fields change, so that older entries are never read.
CACHE_FORMAT = 2
_CONTENT_DIGITS = 16  # hex digits of the file's SHA-256 in its name: 64 bits, to detect a damaged file


def cache_dir() -> Path:
    """The folder of the cached graphs (module docstring); not created here."""
    root = os.environ.get(CACHE_ENV)
    if root:
        return Path(root).expanduser() / "onnx"
    return Path(os.environ.get("XDG_CACHE_HOME") or "~/.cache").expanduser() / "tio-gym" / "onnx"


def weights_sha256(model: TIOFormer) -> str:
    """SHA-256 (hex) of the model's state_dict: each tensor's name, dtype, shape and bytes, in state_dict order."""
    h = hashlib.sha256()
    for name, t in model.state_dict().items():
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy())
    return h.hexdigest()


def source_sha256() -> str:
    """SHA-256 (hex) of the estimator package's Python sources, in file-name order."""
    h = hashlib.sha256()
    for path in sorted(Path(__file__).resolve().parent.glob("*.py")):
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "absent"


def graph_key(model: TIOFormer, batch_size: int = 1, frame: bool = True, opset: int = OPSET,
              dynamic_batch: bool = False) -> str:
    """The cache key (32 hex digits of a SHA-256, module docstring) of the graph estimator.export.export_onnx
    writes for these arguments."""
    fields = {
        "format": CACHE_FORMAT,
        "config": model.config.to_dict(),
        "weights": weights_sha256(model),
        "export": {"batch_size": int(batch_size), "frame": bool(frame), "opset": int(opset),
                   "dynamic_batch": bool(dynamic_batch)},
        "versions": {"torch": torch.__version__, "onnx": _version("onnx"), "onnxruntime": _version("onnxruntime")},
        "source": source_sha256(),
    }
    return hashlib.sha256(json.dumps(fields, sort_keys=True, default=str).encode()).hexdigest()[:32]


def _content_tag(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:_CONTENT_DIGITS]


def _session(data: bytes, threads: int) -> onnxruntime.InferenceSession:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = threads
    return ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])


def _discard(path: Path) -> None:
    try:
        path.unlink()
    except OSError:  # already replaced or removed by another process, or a read-only folder
        pass


def _export(model: TIOFormer, folder: Path, key: str, **settings) -> bytes:
    """Export the graph to a temporary file in `folder`, rename it to its cache name and return its bytes; when
    the folder cannot be written to, export into a temporary folder instead and warn."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{key}-", suffix=".tmp", dir=folder)
    except OSError as e:
        warnings.warn(f"the ONNX graph cache folder {folder} cannot be written to ({e}); exporting for this session "
                      f"only (set {CACHE_ENV} to a writable folder)", RuntimeWarning, stacklevel=3)
        with tempfile.TemporaryDirectory() as scratch:
            return export_onnx(model, Path(scratch) / "step.onnx", **settings).read_bytes()
    os.close(fd)
    try:
        data = export_onnx(model, tmp, **settings).read_bytes()
        os.replace(tmp, folder / f"{key}-{_content_tag(data)}.onnx")
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return data


def onnx_session(model: TIOFormer, batch_size: int = 1, frame: bool = True, opset: int = OPSET,
                 threads: int = 1) -> onnxruntime.InferenceSession:
    """An onnxruntime CPU session (`threads` intra- and inter-op threads) of `model`'s streaming step graph
    (estimator.export.export_onnx with these arguments), loaded from the cache or exported into it (module
    docstring). model: a float32 TIOFormer on the CPU."""
    folder = cache_dir()
    key = graph_key(model, batch_size, frame, opset)
    for path in sorted(folder.glob(f"{key}-*.onnx")):
        try:
            data = path.read_bytes()
        except OSError:
            continue  # removed since the listing
        if path.stem == f"{key}-{_content_tag(data)}":
            try:
                return _session(data, threads)
            except Exception:  # onnxruntime's Fail, InvalidProtobuf, InvalidGraph...: a damaged file, exported again
                pass
        _discard(path)
    data = _export(model, folder, key, batch_size=batch_size, frame=frame, opset=opset)
    return _session(data, threads)

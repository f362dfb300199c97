"""Checkpoints: atomic round trip, safe loading, clear errors."""

import pytest
import torch

from estimator import TIOFormer, TIOFormerConfig, load_checkpoint, save_checkpoint
from estimator import checkpoint as ckpt

SMALL = dict(d_model=32, cnn_channels=(8, 8, 16), imu_channels=(8, 16, 16), view_ff=32, temporal_ff=48,
             summary_hidden=32, head_hidden=32, temporal_layers=2, memory="kv12", views=(0, 1, 3))


def test_round_trip_restores_config_weights_and_extra(tmp_path):
    torch.manual_seed(0)
    m = TIOFormer(TIOFormerConfig(**SMALL))
    m.set_imu_normalization([0.1] * 6, [2.0] * 6)
    path = save_checkpoint(tmp_path / "a" / "m.pt", m, {"epoch": 3, "ate_m": 0.12, "split": ["train", "val"]})
    assert not list(path.parent.glob("*.tmp"))
    m2, extra = load_checkpoint(path)
    assert m2.config == m.config and extra["epoch"] == 3 and not m2.training
    for (k, a), (_, b) in zip(m.state_dict().items(), m2.state_dict().items()):
        assert torch.equal(a, b), k


def test_corrupt_foreign_and_mismatched_files_raise_clear_errors(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable"):
        load_checkpoint(bad)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(ValueError, match="tio_former checkpoint"):
        load_checkpoint(other)
    path = save_checkpoint(tmp_path / "m.pt", TIOFormer(TIOFormerConfig(**SMALL)), {})
    payload = torch.load(path, weights_only=True)
    payload["config"]["d_model"] = 64
    torch.save(payload, path)
    with pytest.raises(ValueError, match="do not match"):
        load_checkpoint(path)
    with pytest.raises(ValueError, match="plain data"):
        save_checkpoint(tmp_path / "x.pt", TIOFormer(TIOFormerConfig(**SMALL)), {"cfg": object()})
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")


def test_missing_pretrained_checkpoint_names_the_file(monkeypatch, tmp_path):
    monkeypatch.setattr(ckpt, "CHECKPOINT_DIR", tmp_path)
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        ckpt.load_pretrained("nope")

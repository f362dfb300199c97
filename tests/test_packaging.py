"""Packaging: the envs and the CLI import without the extras, one version, the license and the extras by use."""

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import tio_gym

ROOT = Path(__file__).resolve().parents[1]
EXTRAS_MODULES = ("stable_baselines3", "tensorboard", "onnx", "onnxruntime", "ray", "minari")

PROBE = textwrap.dedent("""
    import importlib.abc
    import sys

    BLOCKED = {blocked!r}


    class Uninstalled(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ModuleNotFoundError(f"No module named {{name!r}} (not installed)", name=name)
            return None


    sys.meta_path.insert(0, Uninstalled())

    import gymnasium as gym
    import numpy as np

    import envs
    import tio_gym
    from envs.registration import ENV_IDS
    from tio_gym.cli import build_parser

    build_parser()
    for env_id in ENV_IDS:
        env = gym.make(env_id, state_source="ground_truth")
        env.reset(seed=0)
        env.step(np.zeros(4, dtype=np.float32))
        env.close()
    env = gym.make("tio_gym/Waypoints-v0")  # the shipped estimator, on torch alone
    env.reset(seed=0)
    env.step(np.zeros(4, dtype=np.float32))
    vec = gym.make_vec("tio_gym/Hover-v0", num_envs=2, state_source="ground_truth")
    vec.reset(seed=0)
    vec.step(np.zeros((2, 4), dtype=np.float32))
    print("loaded:", sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED))
""")


def test_the_envs_and_the_cli_work_without_the_extras_installed():
    probe = PROBE.format(blocked=EXTRAS_MODULES)
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "loaded: []" in done.stdout


def test_the_version_is_written_once_and_the_license_ships():
    tomllib = pytest.importorskip("tomllib")
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    project = meta["project"]
    assert "version" not in project and project["dynamic"] == ["version"]
    assert meta["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "tio_gym.__version__"}
    assert tio_gym.__version__.count(".") == 2
    assert project["license"] == "MIT" and project["license-files"] == ["LICENSE"]
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "Copyright (c) 2026 the tio-gym developers" in text


def test_the_core_needs_no_extra_and_each_extra_serves_one_use():
    tomllib = pytest.importorskip("tomllib")
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = project["dependencies"]
    assert not {re.split(r"[<>=!~;\[ ]", d)[0] for d in core} & {m.replace("_", "-") for m in EXTRAS_MODULES}
    assert "gymnasium>=1.1" in core and "torch>=2.3,<2.15" in core
    extras = project["optional-dependencies"]
    assert {"rl", "onnx", "ray", "dev"} <= set(extras)
    assert "stable-baselines3>=2.6" in extras["rl"] and any(d.startswith("tensorboard") for d in extras["rl"])
    assert {d.split(">")[0] for d in extras["onnx"]} == {"onnx", "onnxruntime"}
    assert any(d.startswith("ruff") for d in extras["dev"])

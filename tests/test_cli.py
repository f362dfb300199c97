"""The `tio-gym` command line as a user starts it (`python -m tio_gym`, `python -m tio_gym.cli`, the console script),
`--json` and the options that take a fixed set of names."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tio_gym import __version__
from tio_gym.cli import build_parser, main
from tio_gym.command_registry import COMMANDS

ROOT = Path(__file__).resolve().parents[1]


def _commands() -> list[str]:
    build_parser()  # imports the command modules, which register themselves
    assert len(COMMANDS) >= 10
    return list(COMMANDS)


def _help(argv: list[str]) -> str:
    done = subprocess.run(argv + ["--help"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    return done.stdout


@pytest.mark.parametrize("module", ["tio_gym", "tio_gym.cli"])
def test_python_dash_m_help_lists_every_command(module):
    text = _help([sys.executable, "-m", module])
    missing = [name for name in _commands() if name not in text]
    assert not missing, f"python -m {module} --help lacks {missing}:\n{text}"


def test_the_console_script_help_lists_every_command():
    script = shutil.which("tio-gym", path=str(Path(sys.executable).parent)) or shutil.which("tio-gym")
    if script is None:
        pytest.skip("the tio-gym console script is not installed")
    text = _help([script])
    assert all(name in text for name in _commands()), text


def test_json_prints_the_figures_to_stdout_and_the_report_to_stderr(tmp_path, monkeypatch, capsys):
    def report(args):
        print("| figure | 1.5 |")
        return {"figure": 1.5, "rows": [{"name": "a"}]}

    monkeypatch.setitem(COMMANDS, "figures", (report, lambda p: None, "print a report and return its figures"))
    assert main(["figures", "--out", str(tmp_path), "--json"]) == 0
    out, err = capsys.readouterr()
    doc = json.loads(out)  # stdout is the JSON document alone: the figures and where they come from
    meta = {k: doc.pop(k) for k in ("date", "machine", "load_avg_1min", "version")}
    assert meta["version"] == __version__ and "CPUs" in meta["machine"] and len(meta["date"]) == len("2025-01-31 12:00")
    assert doc == {"command": f"tio-gym figures --out {tmp_path} --json", "figure": 1.5, "rows": [{"name": "a"}]}
    assert "| figure | 1.5 |" in err
    assert json.loads((tmp_path / "figures.json").read_text()) == json.loads(out)
    assert main(["figures", "--out", str(tmp_path)]) == 0  # without --json: the report on stdout, no JSON
    assert capsys.readouterr().out == "| figure | 1.5 |\n"


NAMED_OPTIONS = [  # (command and its required arguments, option): each takes one of a fixed set of names
    (["collect"], "--scene"), (["collect"], "--trajectory"), (["bench"], "--only"),
    (["train-estimator", "--data", "d"], "--variant"), (["train-estimator", "--data", "d"], "--imu-calibration"),
    (["eval-estimator", "--data", "d"], "--variants"), (["export-onnx", "--data", "d"], "--variant"),
    (["fly", "--policy", "waypoint"], "--env"), (["fly", "--env", "tio_gym/Hover-v0", "--policy", "waypoint"], "--scene"),
    (["fly", "--env", "tio_gym/Hover-v0", "--policy", "waypoint"], "--state-source"),
    (["train-policy"], "--env"), (["train-policy", "--env", "tio_gym/Hover-v0"], "--algo"),
    (["train-policy", "--env", "tio_gym/Hover-v0"], "--state-source"),
    (["train-policy", "--env", "tio_gym/Hover-v0"], "--action-mode"), (["stress"], "--scenes"),
]


@pytest.mark.parametrize("argv, option", NAMED_OPTIONS)
def test_options_of_fixed_names_refuse_another_in_one_line(argv, option, tmp_path, capsys):
    assert main(argv + [option, "bogus", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"tio-gym {argv[0]}: error: argument {option}"), err
    assert "invalid choice: 'bogus' (choose from '" in err[0] or "invalid choice: 'bogus' (expected one of " in err[0]


def test_help_names_the_choices_and_building_the_parser_loads_no_torch():
    assert "tio_former, naive" in _help([sys.executable, "-m", "tio_gym", "train-estimator"])
    probe = "import sys; from tio_gym.cli import build_parser; build_parser(); print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0 and done.stdout.split()[-1] == "False", done.stdout + done.stderr

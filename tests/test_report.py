"""`tio-gym report`: docs/RESULTS.md from small hand-made --json outputs of bench, eval-estimator, fly and stress,
each figure beside the command, date and machine of its run."""

import json
import os
import time

import pytest

from tio_gym.cli import main
from tio_gym.report import load_run, results_markdown

META = {"date": "2030-01-02 03:04", "machine": "x86_64 (Test CPU), 2 CPUs", "load_avg_1min": 0.5, "version": "9.9"}


def _write(path, doc):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))
    return path.parent


@pytest.fixture
def runs(tmp_path):
    bench = _write(tmp_path / "bench" / "bench.json", {**META, "command": "tio-gym bench --only sim", "figures": [
        {"name": "simulator real-time factor", "value": 41.23, "unit": "x", "target": ">= 30x", "ok": True,
         "how": "120 s flight in 2.9 s"}]})
    row = {"method": "TIO-Former", "ate_p": 0.0771, "ate_p_aligned": 0.0412, "rpe_p": 0.0123, "rpe_r_deg": 0.456, "edr_pct": 1.5,
           "failure_rate_pct": 0.0, "num_sequences": 12}
    seed_rows = [{"seed": k, "checkpoint": f"c{k}.pt", "sha256": f"{k:012d}", "ate_p": 0.07 + 0.01 * k,
                  "ate_p_aligned": 0.04, "edr_pct": 1.5} for k in range(2)]
    seeds = {"tio_former": {"rows": seed_rows, "n": 2, "mean": {"ate_p": 0.075, "ate_p_aligned": 0.04, "edr_pct": 1.5},
                            "std": {"ate_p": 0.00707, "ate_p_aligned": 0.0, "edr_pct": 0.0}}}
    ev = _write(tmp_path / "eval" / "eval_estimator.json", {**META, "command": "tio-gym eval-estimator --data d",
                                                           "data": "data/paper", "test_flights": 7, "rows": [row],
                                                           "seeds": seeds})
    summary = {"episodes": 4, "success_rate": 0.75, "crash_rate": 0.25, "final_error_m_median": 0.212,
               "ate_m_mean": 0.133, "env_steps_per_s": 42.0, "waypoints_reached_mean": 3.5}
    fly_doc = {"env_id": "tio_gym/Waypoints-v0", "policy": "waypoint", "state_source": "estimator",
               "scene": "office", "degradation": "", "summary": summary}
    fly = _write(tmp_path / "fly" / "results.json", fly_doc)  # fly's own file: no command, date or machine
    os.utime(fly / "results.json", (1_900_000_000, 1_900_000_000))
    stat = {"mean": 12.5, "std": 1.5, "n": 2}
    stress = _write(tmp_path / "stress" / "stress.json", {**META, "command": "tio-gym stress --preset quick",
        "report": "runs/stress/report.md",
        "views_headline": {"tio_former": {"fusion": "cross_attention", "mean_rel_ate_pct": 3.5,
                                          "mean_ate_increase_m": 0.035, "mean_failure_pct": 0.0}},
        "pixels_headline": {"tio_former": {"ratio": 0.5, "ate_ratio": {"mean": 1.8, "std": 0.1, "n": 2},
                                           "failure_pct": stat}},
        "closed": [{"state_source": "estimator", "variant": "tio_former", "degradation": "view_loss=2:random",
                    "success_pct": {"mean": 90.0, "std": 0.0, "n": 2}, "crash_pct": {"mean": 5.0, "std": 5.0, "n": 2},
                    "final_error_m": {"mean": 0.2, "std": 0.01, "n": 2}, "episodes": 20}],
        "sensors": {"tio_former": {"rows": [
            {"data": "/d/flight", "sensor": "flight", "ate_p": 0.2, "failure_pct": 5.0, "segments": 12, "ate_ratio": 1.0},
            {"data": "/d/paper-nonoise-test", "sensor": "flight, no noise", "ate_p": 0.25, "failure_pct": 0.0,
             "segments": 12, "ate_ratio": 1.25}]}},
        "reference": {"ate_p": 0.9, "failure_pct": 80.0, "segments": 12}})
    return {"bench": bench, "eval": ev, "fly": fly, "stress": stress}


def test_report_puts_each_figure_beside_the_command_date_and_machine_of_its_run(runs, tmp_path, capsys):
    page = tmp_path / "docs" / "RESULTS.md"
    argv = ["report", *(str(runs[k]) for k in ("fly", "bench", "eval", "stress")), "--markdown", str(page)]
    assert main(argv) == 0
    text = page.read_text()
    # Sections in a fixed order whatever the order of the runs; sources numbered in the order given.
    order = [text.index(f"(`tio-gym {k}`)") for k in ("bench", "eval-estimator", "fly", "stress")]
    assert order == sorted(order)
    assert "| simulator real-time factor | 41.2 x | >= 30x | yes | 120 s flight in 2.9 s | [2] |" in text
    assert "| TIO-Former | 0.077 | 0.041 | 0.0123 | 0.456 | 1.50 | 0.0 | 12 |" in text
    # eval-estimator's seeds: each seed's row, then the mean and sample standard deviation
    assert "| tio_former | 1 | `000000000001` | 0.080 | 0.040 | 1.50 |" in text
    assert "| **tio_former, mean +- std (2 seeds)** |  |  | 0.075 +- 0.007 | 0.040 +- 0.000 | 1.50 +- 0.00 |" in text
    assert "| `tio_gym/Waypoints-v0` | waypoint | estimator | office | none | default | 4 | 75 % | 25 % | 0.212 | " \
           "0.133 | 3.50 waypoints reached | 42.0 | [1] |" in text
    assert "| tio_former | cross_attention | 3.5 % | 0.035 | 0.0 % |" in text
    assert "| tio_former | 0.5 | 1.80 ± 0.10 | 12.5 ± 1.5 |" in text
    assert "| estimator | tio_former | view_loss=2:random | 90 ± 0 | 5 ± 5 | 0.200 ± 0.010 | 20 |" in text
    assert "| tio_former | flight, no noise | `paper-nonoise-test` | 0.250 | 1.25 | 0.0 | 12 |" in text
    sources = text[text.index("## Sources"):]
    assert f"2. `tio-gym bench --only sim`; 2030-01-02 03:04; x86_64 (Test CPU), 2 CPUs, load 0.5, tio-gym 9.9; " \
           f"`{runs['bench'] / 'bench.json'}`" in sources
    # A results.json names no command or machine: the page says so and dates it by the file.
    fly_date = time.strftime("%Y-%m-%d %H:%M", time.localtime(1_900_000_000))
    assert f"1. command not recorded; {fly_date} (file time); machine not recorded;" in sources
    assert f"`tio-gym report {runs['fly']} {runs['bench']}" in text  # the page names the command that wrote it
    assert f"results: {page}" in capsys.readouterr().out


def test_a_folder_prefers_the_json_document_over_results_json(runs):
    folder = runs["fly"]
    doc = json.loads((folder / "results.json").read_text())
    (folder / "fly.json").write_text(json.dumps({**META, "command": "tio-gym fly --realism flight", **doc}))
    run = load_run(folder)
    assert (run.kind, run.command, run.date) == ("fly", "tio-gym fly --realism flight", META["date"])
    assert "| flight |" in results_markdown([run], "tio-gym report x", date="2030-01-01 00:00")


@pytest.mark.parametrize("content, message", [(None, "holds no"), ("[1, 2]", "expected a JSON object"),
                                              ("{not json", "is not JSON"), ('{"a": 1}', "not the JSON of")])
def test_a_run_without_a_known_json_document_is_one_clear_error(tmp_path, capsys, content, message):
    if content is not None:
        (tmp_path / "results.json").write_text(content)
    assert main(["report", str(tmp_path), "--markdown", str(tmp_path / "R.md")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tio-gym report: error:") and message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "R.md").exists()

"""`tio-gym report`: docs/RESULTS.md from the `--json` outputs of `bench`, `eval-estimator`, `fly` and `stress`.

Each run given is a folder (a command's OUT) or one JSON file. In a folder the report reads the document the
command wrote with `--json`, OUT/<command>.json (dashes as underscores): its figures with `command`, `date`,
`machine`, `load_avg_1min` and `version` (tio_gym.cli.run_metadata). Failing that it reads the command's own
OUT/results.json (`fly`, `eval-estimator` and `stress` write one), which names no command line or machine: its
date is then the file's modification time and the others read "not recorded". Every figure on the page
names its source, the command that measured it, when and on which machine, in the list at the end.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

KINDS = ("bench", "eval-estimator", "fly", "stress")  # the page's sections, in this order
TITLES = {"bench": "Speed and memory", "eval-estimator": "Open-loop estimation", "fly": "Closed-loop flights",
          "stress": "Robustness sweeps"}
NOT_RECORDED = "not recorded"


@dataclass(frozen=True)
class Run:
    """One command's JSON document and where its figures come from."""

    kind: str  # one of KINDS
    path: Path  # the JSON file read
    doc: dict[str, Any]
    command: str
    date: str  # local "YYYY-MM-DD HH:MM"
    machine: str

    def source(self) -> str:
        """The source line of the page's list: command, date, machine, load, version, file."""
        load = self.doc.get("load_avg_1min")
        machine = self.machine + (f", load {load:.1f}" if isinstance(load, (int, float)) else "")
        version = f", tio-gym {self.doc['version']}" if self.doc.get("version") else ""
        command = f"`{self.command}`" if self.command != NOT_RECORDED else "command not recorded"
        return f"{command}; {self.date}; {machine}{version}; `{self.path}`"


def _kind_of_results(doc: dict[str, Any]) -> str | None:
    """The command that wrote a results.json, from its keys."""
    if "env_id" in doc and "summary" in doc:
        return "fly"
    if "rows" in doc and "test_flights" in doc:
        return "eval-estimator"
    if "run" in doc and "config" in doc:
        return "stress"
    return None


def _read(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(doc).__name__}")
    return doc


def load_run(path: str | os.PathLike) -> Run:
    """The run of a folder or JSON file (module docstring); ValueError when it holds no document of KINDS."""
    path = Path(path)
    if path.is_dir():
        named = [path / f"{k.replace('-', '_')}.json" for k in KINDS]
        found = [p for p in named if p.is_file()]
        if len(found) > 1:
            raise ValueError(f"{path} holds the --json output of several commands ({', '.join(p.name for p in found)}); "
                             "name the file")
        if not found and (path / "results.json").is_file():
            found = [path / "results.json"]
        if not found:
            raise ValueError(f"{path} holds no {', '.join(p.name for p in named)} or results.json; run the command "
                             "with --out there and --json")
        path = found[0]
    elif not path.is_file():
        raise ValueError(f"{path}: no such run folder or JSON file")
    doc = _read(path)
    stem = path.stem.replace("_", "-")
    kind = stem if stem in KINDS else _kind_of_results(doc)
    if kind is None:
        raise ValueError(f"{path}: not the JSON of {', '.join(KINDS)} (expected a file named <command>.json or a "
                         "results.json of fly, eval-estimator or stress)")
    date = doc.get("date") or time.strftime("%Y-%m-%d %H:%M", time.localtime(path.stat().st_mtime)) + " (file time)"
    return Run(kind, path, doc, str(doc.get("command") or NOT_RECORDED), str(date),
               str(doc.get("machine") or f"machine {NOT_RECORDED}"))


def _f(v: Any, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return f"{v:.{digits}f}"
    return str(v)


def _pm(s: Any, digits: int = 1) -> str:
    """A stress statistic ({mean, std, n}) as 'mean ± std' (the mean alone for one value)."""
    if not isinstance(s, dict):
        return _f(s, digits)
    return f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f}" if s.get("n", 1) > 1 else f"{s['mean']:.{digits}f}"


def _bench(runs: list[tuple[int, Run]]) -> list[str]:
    lines = ["| figure | measured | target | met | how | source |", "| --- | --- | --- | --- | --- | --- |"]
    for n, r in runs:
        for f in r.doc.get("figures", []):
            lines.append(f"| {f['name']} | {f['value']:,.3g} {f['unit']} | {f['target']} | "
                         f"{'yes' if f['ok'] else 'NO'} | {f['how']} | [{n}] |")
    return lines


def _eval(runs: list[tuple[int, Run]]) -> list[str]:
    from tio_gym.evaluation import markdown_table
    from tio_gym.model_card import seeds_table

    lines: list[str] = []
    for n, r in runs:
        d = r.doc
        lines += [f"Test split of `{d.get('data', '?')}`, {d.get('test_flights', '?')} flights, 4-7 m segments "
                  f"(docs/design.md section 10) [{n}]:", "", markdown_table(d["rows"]), ""]
        seeds = seeds_table(d, cite=f" [{n}]")
        if seeds:  # eval-estimator --seed-checkpoints: the variants' figures per training seed
            lines += [seeds.rstrip("\n"), ""]
    return lines[:-1]


def _realism(r: Run) -> str:
    if r.doc.get("realism"):
        return str(r.doc["realism"])
    words = r.command.split()
    return words[words.index("--realism") + 1] if "--realism" in words[:-1] else "default"


def _fly(runs: list[tuple[int, Run]]) -> list[str]:
    lines = ["| env | policy | state source | scene | degradation | realism | episodes | success | crash | "
             "final error (m, median) | ATE (m, mean) | task | env steps/s | source |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for n, r in runs:
        d, s = r.doc, r.doc["summary"]
        if "waypoints_reached_mean" in s:
            task = f"{_f(s['waypoints_reached_mean'], 2)} waypoints reached"
        elif "coverage_mean" in s:
            task = f"coverage {_f(s['coverage_mean'])} (floor plan {_f(s.get('plan_coverage_mean'))})"
        else:
            task = "-"
        lines.append(f"| `{d['env_id']}` | {d['policy']} | {d['state_source']} | {d['scene']} | "
                     f"{d.get('degradation') or 'none'} | {_realism(r)} | {s['episodes']} | "
                     f"{100 * s['success_rate']:.0f} % | {100 * s['crash_rate']:.0f} % | "
                     f"{_f(s.get('final_error_m_median'))} | {_f(s.get('ate_m_mean'))} | {task} | "
                     f"{s['env_steps_per_s']:.1f} | [{n}] |")
    if any(_realism(r) == "default" for _, r in runs):
        from envs.realism import DEFAULT_REALISM

        lines += ["", f"Realism `default`: the envs' default sensing realism, `{DEFAULT_REALISM}` "
                      "(docs/design.md section 4a)."]
    return lines


def _stress(runs: list[tuple[int, Run]]) -> list[str]:
    lines: list[str] = []
    for n, r in runs:
        d = r.doc
        lines += [f"Sweep [{n}]" + (f", full report `{d['report']}`" if d.get("report") else "") + ":", ""]
        if d.get("views_headline"):
            lines += ["| lost views: variant | fusion | mean relative ATE increase | mean ATE increase (m) | "
                      "mean failure |", "| --- | --- | --- | --- | --- |"]
            lines += [f"| {v} | {h.get('fusion', '-')} | {h['mean_rel_ate_pct']:.1f} % | "
                      f"{_f(h.get('mean_ate_increase_m'))} | {h['mean_failure_pct']:.1f} % |"
                      for v, h in d["views_headline"].items()]
            lines.append("")
        if d.get("pixels_headline"):
            lines += ["| missing pixels: variant | ratio | ATE / clean | failure (%) |", "| --- | --- | --- | --- |"]
            lines += [f"| {v} | {h['ratio']:g} | {_pm(h['ate_ratio'], 2)} | {_pm(h['failure_pct'])} |"
                      for v, h in d["pixels_headline"].items()]
            lines.append("")
        if d.get("sensors"):
            lines += ["| sensor model: variant | sensor model | data | ATE_p (m) | x nominal | failure (%) | segments |",
                      "| --- | --- | --- | --- | --- | --- | --- |"]
            lines += [f"| {v} | {r['sensor']} | `{Path(r['data']).name}` | {r['ate_p']:.3f} | {r['ate_ratio']:.2f} | "
                      f"{r['failure_pct']:.1f} | {r['segments']} |"
                      for v, e in d["sensors"].items() for r in e["rows"]]
            lines.append("")
        if d.get("closed"):
            lines += ["| closed loop: state source | variant | degradation | success (%) | crash (%) | "
                      "final error (m, median) | episodes |", "| --- | --- | --- | --- | --- | --- | --- |"]
            lines += [f"| {c['state_source']} | {c['variant']} | {c['degradation'] or 'none'} | "
                      f"{_pm(c['success_pct'], 0)} | {_pm(c['crash_pct'], 0)} | {_pm(c['final_error_m'], 3)} | "
                      f"{c['episodes']} |" for c in d["closed"]]
            lines.append("")
        for key, name in (("reference", "zero motion"), ("reference_imu", "learned IMU-only model")):
            if d.get(key):
                ref = d[key]
                lines += [f"Open-loop reference, {name}: ATE_p {ref['ate_p']:.3f} m, failure "
                          f"{ref['failure_pct']:.0f} % over {ref['segments']} segments.", ""]
    return lines[:-1] if lines and lines[-1] == "" else lines


SECTIONS = {"bench": _bench, "eval-estimator": _eval, "fly": _fly, "stress": _stress}


def results_markdown(runs: Sequence[Run], command: str, date: str | None = None) -> str:
    """The page: one section per kind present (KINDS order), each figure citing its run's number in the
    sources list at the end."""
    date = date or time.strftime("%Y-%m-%d %H:%M")
    numbered = list(enumerate(runs, 1))
    lines = ["# tio-gym results", "",
             f"Written by `{command}` on {date} from the `--json` outputs of the runs listed under Sources; "
             "each figure cites its run [n]: the command that measured it, when, and on which machine. Speed "
             "figures depend on the machine and on what else ran on it (the load average at the run's start). "
             "Re-make the page after new runs with `tio-gym report RUN...`.", ""]
    for kind in KINDS:
        mine = [(n, r) for n, r in numbered if r.kind == kind]
        if mine:
            lines += [f"## {TITLES[kind]} (`tio-gym {kind}`)", ""] + SECTIONS[kind](mine) + [""]
    lines += ["## Sources", ""] + [f"{n}. {r.source()}" for n, r in numbered]
    return "\n".join(lines) + "\n"


def write_results(paths: Sequence[str | os.PathLike], markdown_path: str | os.PathLike = "docs/RESULTS.md",
                  command: str = "tio-gym report") -> dict[str, Any]:
    """Read every run of `paths`, write the page to markdown_path (atomically) and return a summary:
    ``markdown`` (its path) and ``runs`` (kind, file, command, date, machine of each)."""
    if not paths:
        raise ValueError("tio-gym report needs at least one run folder or JSON file")
    runs = [load_run(p) for p in paths]
    out = Path(markdown_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(results_markdown(runs, command))
    os.replace(tmp, out)
    return {"markdown": str(out), "runs": [{"kind": r.kind, "file": str(r.path), "command": r.command,
                                            "date": r.date, "machine": r.machine} for r in runs]}

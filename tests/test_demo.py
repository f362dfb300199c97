"""`tio-gym demo` writes its report, plots and table from the shipped defaults."""

from pathlib import Path

from tio_gym.cli import main


def test_demo_writes_report_plots_and_prints_the_table(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--json"]) == 0
    out = capsys.readouterr().out
    assert "| method | ATE_p (m)" in out and "TIO-Former (streaming)" in out and "IMU dead reckoning" in out
    report = (tmp_path / "report.md").read_text()
    assert "office" in report and "![paths](paths.png)" in report
    for name in ("paths.png", "errors.png", "tof.png"):
        assert (tmp_path / name).stat().st_size > 5_000
    assert Path(tmp_path / "demo.json").is_file()

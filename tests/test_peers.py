"""`tio-gym bench --only peers`: every env's real-time factor, and its ratio to PyFlyt's timed in the same rounds."""

import pytest

from tio_gym import peers


def _by_name(figures):
    return {f.name: f for f in figures}


@pytest.mark.slow
def test_without_pyflyt_the_envs_are_timed_and_one_line_says_why_there_is_no_ratio(monkeypatch, capsys):
    monkeypatch.setattr(peers, "pyflyt_installed", lambda: False)
    figs = _by_name(peers.realtime_factors(steps=8, rounds=1, scene="empty_room"))
    assert capsys.readouterr().out.strip() == peers.PYFLYT_MISSING
    assert not any("PyFlyt" in name for name in figs)
    for name in ("Waypoints env, ground truth", "Waypoints env, estimator", "vector env of 8, estimator, 1 process",
                 "vector env of 8, estimator, 2 workers"):
        assert figs[f"{name} real-time factor"].value > 0
    ratio = figs["vector env of 8, 2 workers / 1 process (estimator)"].value
    one = figs["vector env of 8, estimator, 1 process real-time factor"].value
    assert ratio == pytest.approx(figs["vector env of 8, estimator, 2 workers real-time factor"].value / one)


@pytest.mark.slow
def test_every_env_is_given_as_a_multiple_of_pyflyts_real_time_factor():
    pytest.importorskip("PyFlyt")
    figs = _by_name(peers.realtime_factors(steps=8, rounds=1, scene="empty_room"))
    ref = figs["PyFlyt QuadX-Waypoints-v4 real-time factor, defaults (the reference)"].value
    assert ref > 0 and figs["PyFlyt QuadX-Waypoints-v4 real-time factor, hovering (flight mode 6)"].value > 0
    for name in ("Waypoints env, ground truth", "Waypoints env, estimator", "vector env of 8, estimator, 1 process",
                 "vector env of 8, estimator, 2 workers"):
        rtf = figs[f"{name} real-time factor"].value
        assert figs[f"{name} / PyFlyt's (defaults)"].value == pytest.approx(rtf / ref)

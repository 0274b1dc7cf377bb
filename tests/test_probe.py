"""Input probes: a hand-made controller that reads the raw log height is caught by the probe."""

import json
import re

import pandas as pd
import pytest
from typer.testing import CliRunner

from cranebench.cli import app
from cranebench.evaluation import EvalConfig, run_evaluation
from cranebench.perturbations import parse_spec
from cranebench.probe import ProbeError, channels, parse_levels, probe, select_channels, write

CUE = "cranebench.probe:LogHeightCue"
runner = CliRunner()


def test_channels_units_and_specs():
    chans = {c.name: c for c in channels()}
    assert list(chans)[:4] == ["log_x", "log_y", "log_z", "log_yaw"] and len(chans) == 4 + 3 * 6
    assert chans["log_z"].spec(-2) == "observation-offset:columns=log_z,offset=-0.02"
    assert chans["q1"].spec(5) == "observation-offset:columns=q1,offset=0.01"
    assert chans["dq5"].spec(2) == "observation-offset:columns=dq5,offset=0.03"  # 2% of q5's 1.5 rad/s
    assert chans["log_yaw"].spec(-5) == chans["log_yaw"].spec(5) == "orientation-noise:yaw_deg=5.0,mode=sign"
    for c in chans.values():
        assert len(parse_spec(c.spec(-5))) == 1
    assert parse_levels(None) == (-5.0, -2.0, 2.0, 5.0) and parse_levels("2,-1,2") == (-1.0, 2.0)
    with pytest.raises(ProbeError, match="nonzero"):
        parse_levels("0,1")
    with pytest.raises(ProbeError, match="unknown channel 'yaw'"):
        select_channels(["log_z", "yaw"])


def test_probe_ranks_the_raw_log_height_first_and_leaves_q5_speed_untouched(tmp_path):
    def make_config(perturb):
        return EvalConfig(policy=CUE, perturb=perturb, episodes=4, seed=0, workers=1, batch=4, trajectories=0,
                          results_dir=str(tmp_path))

    result = probe(CUE, select_channels(["dq5", "log_z"]), (-2.0, 2.0), make_config, run_evaluation)
    assert result["nominal"]["successes"] == 4
    first, second = result["ranking"]
    assert first["channel"] == "log_z" and first["max_drop"] == 1.0 and first["worst"]["successes"] == 0
    assert first["worst"]["drop_ci95"][0] > 0  # paired with nominal: the drop is significant even on 4 episodes
    assert second["channel"] == "dq5" and second["max_drop"] == 0.0
    # The controller reads no speed: an offset there leaves every episode exactly as it was.
    store = tmp_path / "cranebench.probe.LogHeightCue"
    nominal = pd.read_parquet(store / "nominal" / "seed0" / "episodes.parquet")
    for offset in ("-0.03", "0.03"):
        cell = pd.read_parquet(store / f"observation-offset_columns=dq5_offset={offset}" / "seed0" / "episodes.parquet")
        pd.testing.assert_series_equal(cell["cycle_time_s"], nominal["cycle_time_s"])
        pd.testing.assert_series_equal(cell["energy_q1_q4_J"], nominal["energy_q1_q4_J"])

    png, js = write(result, tmp_path / "probe.png")
    assert png.stat().st_size > 10_000 and json.loads(js.read_text())["ranking"][0]["channel"] == "log_z"

    # The command reads the same cells back from the store (nothing reruns) and prints the ranking.
    out = tmp_path / "cli.png"
    res = runner.invoke(app, ["probe", CUE, "--channels", "dq5,log_z", "--offsets=-2,2", "--episodes", "4",
                              "--workers", "1", "--results", str(tmp_path), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert re.search(r"│\s*1\s*│\s*log_z\s*│\s*-0.02\s*│\s*0/4", res.output), res.output
    assert re.search(r"│\s*2\s*│\s*dq5\s*│", res.output), res.output
    assert out.exists() and json.loads(out.with_suffix(".json").read_text())["command"].startswith("cranebench ")
    bad = runner.invoke(app, ["probe", CUE, "--offsets", "0", "--results", str(tmp_path)])
    assert bad.exit_code == 2 and "nonzero" in bad.output

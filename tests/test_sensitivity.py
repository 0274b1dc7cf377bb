import json
import pickle

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

import cranebench.evaluation as evaluation
from cranebench.cli import app
from cranebench.evaluation import (
    EvaluationError,
    episode_seed,
    run_evaluation,
    simulate,
)
from cranebench.sensitivity import (
    analyze,
    make_design,
    parse_params,
    sensitivity_config,
)

runner = CliRunner()
PARAMS = ["slope.grade=0:0.3", "log.mass_scale=1:2"]


class Inline:
    """The local runner in this process (no worker start-up), counting the episodes it runs and
    optionally interrupted after `stop_after` of them, as a kill would."""

    def __init__(self, stop_after=None):
        self.ran, self.stop_after = [], stop_after

    def __call__(self, config, ref, todo, traj_dir, keep):
        def emit(record, trace):
            keep(record)
            self.ran.append(record["episode"])
            if self.stop_after is not None and len(self.ran) >= self.stop_after:
                raise KeyboardInterrupt

        simulate(config, ref, todo, emit)


def test_design_runs_resumes_without_rerunning_and_repeats(tmp_path, monkeypatch):
    config = sensitivity_config("scripted", PARAMS, n=2, results_dir=tmp_path / "a", batch=2)
    assert config.episodes == 2 * (2 + 2) and pickle.loads(pickle.dumps(config)) == config  # travels to workers
    first = Inline(stop_after=3)
    monkeypatch.setattr(evaluation, "_run_local", first)
    with pytest.raises(KeyboardInterrupt):
        run_evaluation(config)
    out = tmp_path / "a" / "scripted" / config.design.key / "seed0"
    log = out / "episodes.jsonl"
    kept = [json.loads(line) for line in log.read_text().splitlines()]
    assert len(kept) == 3 and not (out / "episodes.parquet").exists()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["design"]["method"] == "sobol" and manifest["design"]["n"] == 2 and manifest["design"]["seed"] == 0
    assert [p["name"] for p in manifest["design"]["params"]] == ["slope.grade", "log.mass_scale"]
    assert manifest["condition"] == config.design.key == "design-sobol_slope.grade=0..0.3_log.mass_scale=1..2"
    # Mark the kept records (a rerun that recomputed them would overwrite the mark), tear the last line.
    for r in kept:
        r["cycle_time_s"] = -1.0
    log.write_text("".join(json.dumps(r) + "\n" for r in kept) + '{"episode": 7, "succ')
    second = Inline()
    monkeypatch.setattr(evaluation, "_run_local", second)
    frame = run_evaluation(config)
    assert sorted(second.ran) == sorted(set(range(8)) - {r["episode"] for r in kept})
    assert list(frame["episode"]) == list(range(8))
    assert sorted(frame.loc[frame["cycle_time_s"] == -1.0, "episode"]) == sorted(r["episode"] for r in kept)
    # Each record holds its episode's parameter vector, and the episode's perturbations were applied.
    for i, row in frame.iterrows():
        assert (row["x_slope.grade"], row["x_log.mass_scale"]) == config.design.rows[i]
        # One seed per Saltelli block (D + 2 = 4 rows), as eval seeds its episode `block`: common random numbers.
        assert row["seed"] == episode_seed(0, i // 4)
    assert frame["x_slope.grade"].between(0, 0.3).all() and frame["x_log.mass_scale"].between(1, 2).all()

    # The same command through the CLI, another batch size, another folder: the same records.
    monkeypatch.setattr(evaluation, "_run_local", Inline())
    result = runner.invoke(app, ["sensitivity", "scripted", *sum((["--param", p] for p in PARAMS), []), "--n", "2",
                                 "--workers", "1", "--batch", "3", "--results", str(tmp_path / "b")])
    assert result.exit_code == 0, result.output
    assert "ST (± 95%)" in result.output and "sensitivity.json" in result.output
    again = pd.read_parquet(tmp_path / "b" / "scripted" / config.design.key / "seed0" / "episodes.parquet")
    marked = frame["cycle_time_s"] == -1.0
    pd.testing.assert_frame_equal(frame.drop(columns="cycle_time_s"), again.drop(columns="cycle_time_s"))
    assert (frame.loc[~marked, "cycle_time_s"] == again.loc[~marked, "cycle_time_s"]).all()
    analysis = json.loads((tmp_path / "b" / "scripted" / config.design.key / "seed0" / "sensitivity.json").read_text())
    assert analysis["params"] == ["slope.grade", "log.mass_scale"] and analysis["episodes"] == 8

    # Records that are not this design's are refused in one line, before anything runs.
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    rows[0]["x_slope.grade"] = 0.123
    log.write_text("".join(json.dumps(r) + "\n" for r in rows))
    (out / "summary.json").unlink()
    with pytest.raises(EvaluationError, match="not this design's"):
        run_evaluation(sensitivity_config("scripted", PARAMS, n=4, results_dir=tmp_path / "a", batch=2))


def test_designs_are_prefixes_so_a_larger_n_extends_a_stored_one():
    params = parse_params(PARAMS)
    for method, n in (("sobol", 4), ("morris", 3)):
        small, large = make_design(params, method, n, seed=5), make_design(params, method, 2 * n, seed=5)
        assert small.key == large.key and large.rows[:small.episodes] == small.rows
        assert make_design(params, method, n, seed=6).rows != small.rows


def _synthetic(method, n=512, levels=4):
    design = make_design(parse_params(["slope.grade=0:1", "mass.scale=1:2"]), method, n, seed=3, levels=levels)
    x = np.array(design.rows)
    success = x[:, 0] > 0.5  # success depends on the grade alone
    frame = pd.DataFrame({"episode": np.arange(len(x)), "success": success,
                          # cycle time of successful episodes depends on the mass scale alone
                          "cycle_time_s": np.where(success, 5.0 + 3.0 * x[:, 1], 40.0),
                          "energy_q1_q4_J": 1e4 * (1.0 + x[:, 0] + 0.0 * x[:, 1]),
                          "x_slope.grade": x[:, 0], "x_mass.scale": x[:, 1]})
    return frame, design.describe()


def test_sobol_indices_of_synthetic_records_single_out_the_parameter_that_matters():
    frame, design = _synthetic("sobol")
    a = analyze(frame, design)
    s = a["outputs"]["success"]
    assert s["ST"][0] > 0.9 and s["S1"][0] > 0.85 and abs(s["ST"][1]) < 0.05 and abs(s["S1"][1]) < 0.05
    assert 0 < s["ST_conf"][0] < 0.2
    ct = a["outputs"]["cycle_time_s"]
    # Only base samples whose episodes all succeeded: both grades above 0.5, about a quarter.
    assert 0.15 < ct["blocks"] / 512 < 0.35 and ct["episodes"] == 4 * ct["blocks"]
    assert ct["ST"][1] > 0.9 and abs(ct["ST"][0]) < 0.05
    assert a["outputs"]["energy_q1_q4_J"]["ST"][0] > 0.9
    assert analyze(frame, design) == a  # the bootstrap is seeded
    # A constant output has no indices, and says why.
    frame["success"] = True
    assert analyze(frame, design)["outputs"]["success"]["note"] == "the output is constant over the design"


def test_morris_screening_of_synthetic_records():
    frame, design = _synthetic("morris", n=40)
    s = analyze(frame, design)["outputs"]["success"]
    assert s["mu_star"][0] > 0.5 and s["mu_star"][1] == 0.0


def test_report_has_the_global_sensitivity_section(tmp_path):
    from cranebench.report import build_report

    frame, design = _synthetic("sobol", n=64)
    run = tmp_path / "store" / "scripted" / "design-sobol_x" / "seed0"
    run.mkdir(parents=True)
    frame.assign(termination="x", log_x_m=0.0, log_y_m=0.0).to_parquet(run / "episodes.parquet")
    (run / "manifest.json").write_text(json.dumps({"policy": "scripted", "perturbations": [], "design": design,
                                                   "command": "cranebench sensitivity scripted"}))
    build_report(tmp_path / "store", tmp_path / "rep", fmt="md", render=False)
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "## 9. Global sensitivity" in md and "### 9.1. scripted: Sobol design over 2 parameters" in md
    assert "Figure 9.1a." in md and "Figure 9.1b." in md
    for name in ("sensitivity_1_indices.png", "sensitivity_1_scatter.png"):
        assert (tmp_path / "rep" / "figures" / name).stat().st_size > 10_000


@pytest.mark.parametrize("args,message", [
    (["--param", "slope.grade=0.3:0"], "--param 'slope.grade=0.3:0': the range needs finite LO < HI, got 0.3:0"),
    (["--param", "slope.grde=0:1"], "slope has no parameter 'grde'; numeric parameters: grade, heading_deg"),
    (["--param", "wobble.x=0:1"], "unknown perturbation kind 'wobble'; valid kinds:"),
    (["--param", "slope.grade=0:x"], "the range must be LO:HI with two numbers"),
    (["--param", "slope.grade"], "--param 'slope.grade' must look like KIND.PARAM=LO:HI"),
    (["--param", "slope.grade=0:2"], "leaves the valid range: slope grade must be in [-1, 1]"),
    (["--param", "orientation-noise.mode=0:1"], "orientation-noise.mode is not numeric"),
    (["--param", "action-delay.decisions=0:1.5"], "is a whole number; give whole-number bounds"),
    (["--param", "slope.grade=0:0.1", "--param", "slope.grade=0:0.2"], "--param slope.grade is given more than once"),
    ([], "sensitivity needs at least one --param KIND.PARAM=LO:HI"),
    (["--param", "slope.grade=0:0.1", "--n", "6"], "--n must be a power of 2 for a Sobol' design"),
    (["--param", "slope.grade=0:0.1", "--method", "lhs"], "--method must be sobol or morris, got 'lhs'"),
    (["--param", "slope.grade=0:0.1", "--seed", "-1"], "--seed must be an integer >= 0, got -1"),
])
def test_bad_input_gets_one_line_and_exit_2(args, message, tmp_path):
    result = runner.invoke(app, ["sensitivity", "scripted", *args, "--results", str(tmp_path)])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1, result.output
    assert message in result.output
    assert not any(tmp_path.iterdir())


def test_common_random_numbers_per_block_keep_an_episodes_own_luck_out_of_the_indices():
    """Success as an episode's own luck (its seed's draw) against a threshold set by the grade: seeded
    per block, the inert mass scale gets no index; seeded per row, it would get the luck's."""
    design = make_design(parse_params(["slope.grade=0:1", "mass.scale=1:2"]), "sobol", 512, seed=3)
    x = np.array(design.rows)
    for seeds, inert_is_clean in (([design.seed_index(i) for i in range(len(x))], True), (range(len(x)), False)):
        luck = np.array([np.random.default_rng(episode_seed(0, s)).random() for s in seeds])
        success = luck < 0.2 + 0.6 * x[:, 0]
        frame = pd.DataFrame({"episode": np.arange(len(x)), "success": success, "cycle_time_s": 5.0,
                              "energy_q1_q4_J": 1e4, "x_slope.grade": x[:, 0], "x_mass.scale": x[:, 1]})
        s = analyze(frame, design.describe())["outputs"]["success"]
        if inert_is_clean:
            assert abs(s["ST"][1]) < 0.05 and s["ST"][0] > 0.3
        else:
            assert s["ST"][1] > 0.3  # the luck shows up as the inert parameter's total index

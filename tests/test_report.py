import base64
import json
import math
import re

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from cranebench.cli import app
from cranebench.report import ReportError, build_report, tip_kinematics
from cranebench.stats import (
    holm,
    mcnemar_exact,
    mean_interval,
    retention_score_interval,
    wilson_interval,
)


def _records(n, successes, rng, energy_kJ):
    success = np.zeros(n, bool)
    success[rng.choice(n, successes, replace=False)] = True
    rows = []
    for i in range(n):
        rows.append({"episode": i, "seed": 1000 + i, "success": bool(success[i]),
                     "termination": "success" if success[i] else "timeout",
                     "cycle_time_s": float(rng.uniform(3, 6)) if success[i] else 40.0,
                     "energy_q1_q4_J": float(rng.normal(energy_kJ, 1.0) * 1e3),
                     "log_x_m": float(rng.uniform(-2.5, 0.5)), "log_y_m": float(rng.uniform(-5.2, -3.4)),
                     "log_yaw_rad": 0.0, **{f"end_q{k}": float(rng.normal()) for k in range(1, 7)},
                     **{f"grasp_q{k}": float(rng.normal()) if success[i] else math.nan for k in range(1, 7)}})
    return pd.DataFrame(rows)


def _store(root, policy, condition, perturbations, frame, traj=True):
    run = root / policy / condition / "seed0"
    (run / "trajectories").mkdir(parents=True)
    frame.to_parquet(run / "episodes.parquet", index=False)
    (run / "manifest.json").write_text(json.dumps({"policy": policy, "policy_sha256": "ab" * 32,
                                                   "perturbations": perturbations, "command": f"cranebench eval {policy}"}))
    if traj:
        t = np.arange(0, 4, 0.02)
        v = np.stack([np.sin(t), np.cos(t), 0 * t], axis=1)
        pd.DataFrame({"t_s": t, "x_m": 0, "y_m": 0, "z_m": 0, "vx_m_s": v[:, 0], "vy_m_s": v[:, 1],
                      "vz_m_s": v[:, 2]}).to_parquet(run / "trajectories" / "episode_000000.parquet")
    return frame


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    rng = np.random.default_rng(0)
    frames = {
        ("A", "nominal"): _store(root, "A", "nominal", [], _records(50, 45, rng, 20.0)),
        ("B", "nominal"): _store(root, "B", "nominal", [], _records(50, 40, rng, 8.0)),
        ("A", "slope"): _store(root, "A", "slope_grade=0.176_heading_deg=0.0",
                               [{"kind": "slope", "grade": 0.176, "heading_deg": 0.0}], _records(50, 25, rng, 20.0), traj=False),
    }
    for g in (0.0, 0.1, 0.2):
        frames[("A", f"sweep{g}")] = _store(root, "A", f"slope_grade={g}_heading_deg=0.0",
                                            [{"kind": "slope", "grade": g, "heading_deg": 0.0}],
                                            _records(20, int(20 - 40 * g), rng, 20.0), traj=False)
    out = root / "report"
    written = build_report(root, out, fmt="both", reference="A", policies_dir=root / "nopolicies")
    return frames, out, written


def _row(md, first_cells):
    for line in md.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[:len(first_cells)] == first_cells:
            return cells
    raise AssertionError(f"no row {first_cells}")


def test_tables_equal_numbers_from_the_records(store):
    frames, out, _ = store
    md = (out / "report.md").read_text()
    for policy in ("A", "B"):
        f = frames[(policy, "nominal")]
        k, n = int(f["success"].sum()), len(f)
        row = _row(md, [policy, str(n)])
        assert row[2] == f"{100 * k / n:.1f}%"
        lo, hi = wilson_interval(k, n)
        assert row[3] == f"{100 * lo:.1f}-{100 * hi:.1f}%"
        m, mlo, mhi = mean_interval(f.loc[f["success"], "cycle_time_s"].to_numpy())
        assert row[4] == f"{m:.2f} [{mlo:.2f}, {mhi:.2f}]"
        m, mlo, mhi = mean_interval(f.loc[f["success"], "energy_q1_q4_J"].to_numpy() / 1e3)
        assert row[6] == f"{m:.1f} [{mlo:.1f}, {mhi:.1f}]"
    a, b = frames[("A", "nominal")], frames[("B", "nominal")]
    rel = b.loc[b["success"], "energy_q1_q4_J"].mean() / a.loc[a["success"], "energy_q1_q4_J"].mean()
    assert _row(md, ["B", "50"])[5] == f"{rel:.2f}"
    slope = frames[("A", "slope")]
    r, lo, hi = retention_score_interval(slope["success"].to_numpy(), a["success"].to_numpy())
    row = _row(md, ["A", "slope"])
    assert row[4] == f"{100 * r:.1f}% ({100 * lo:.1f}-{100 * hi:.1f}%)"
    assert row[5] == "A: 51%"  # the paper's value beside ours, named by its policy
    # Exact McNemar p per cell, and Holm over the table's four cells (slope and three sweep points).
    cells = [frames[("A", "slope")]] + [frames[("A", f"sweep{g}")] for g in (0.0, 0.1, 0.2)]
    p = [mcnemar_exact(c["success"].to_numpy(), a["success"].to_numpy()[:len(c)]) for c in cells]
    adjusted = holm(p)
    def fmt(x):
        return "<0.001" if x < 0.001 else f"{x:.3f}"

    assert row[6] == fmt(p[0])
    assert row[7] == ("lower" if adjusted[0] <= 0.05 else "no") + f" ({fmt(adjusted[0])})"
    assert adjusted[0] <= 0.05 and row[7].startswith("lower")  # 25/50 against 45/50
    assert _row(md, ["A", "slope:grade=0"])[7].startswith("no")  # 20/20 against 45/50
    ok = slope[slope["success"]]
    m, mlo, mhi = mean_interval(ok["cycle_time_s"].to_numpy())
    assert row[8] == f"{m:.2f} [{mlo:.2f}, {mhi:.2f}]"
    assert "Cycle time and energy: means over successful cycles only" in md
    assert "Holm's correction over the 4 tests of this table" in md


def test_pdf_opens_and_holds_the_tables(store):
    from pypdf import PdfReader

    frames, out, written = store
    text = " ".join(p.extract_text() for p in PdfReader(written["pdf"]).pages)
    assert "Performance" in text and "Sensitivity" in text
    f = frames[("A", "nominal")]
    assert f"{100 * f['success'].mean():.1f}%" in text


def test_every_figure_exists_and_is_not_empty(store):
    _, out, _ = store
    md = (out / "report.md").read_text()
    figures = re.findall(r"\]\((figures/[^)]+)\)", md)
    assert {"figures/energy.png", "figures/tip_profiles.png", "figures/failure_map.png",
            "figures/grasp_posture.png", "figures/sweeps.png"} <= set(figures)
    for fig in figures:
        assert (out / fig).stat().st_size > 5000


def test_tip_kinematics_of_a_circle():
    t = np.arange(0, 2, 0.02)
    frame = pd.DataFrame({"t_s": t, "vx_m_s": np.cos(t), "vy_m_s": np.sin(t), "vz_m_s": 0 * t})
    s = tip_kinematics(frame)
    np.testing.assert_allclose(s["speed"], 1.0)
    np.testing.assert_allclose(s["accel"][2:-2], 1.0, atol=1e-3)  # unit circle at 1 rad/s
    np.testing.assert_allclose(s["jerk"][3:-3], 1.0, atol=1e-2)


def test_missing_or_empty_store_gets_one_line(tmp_path):
    with pytest.raises(ReportError, match="does not exist"):
        build_report(tmp_path / "nope", tmp_path / "out")
    (tmp_path / "empty").mkdir()
    result = CliRunner().invoke(app, ["report", "--results", str(tmp_path / "empty"), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2 and "holds no finished evaluation" in result.output
    assert "Traceback" not in result.output


def test_suite_evaluates_every_preset_and_sweep_and_reports(tmp_path):
    from cranebench.cli import PAPER_PRESETS

    result = CliRunner().invoke(app, ["suite", "--episodes", "2", "--sweep-episodes", "1", "--workers", "1",
                                      "--results", str(tmp_path / "r"), "--out", str(tmp_path / "rep"),
                                      "--policies-dir", str(tmp_path / "none")])
    assert result.exit_code == 0, result.output
    runs = sorted((tmp_path / "r" / "scripted").glob("*/seed0/episodes.parquet"))
    # 7 presets, 8 slope grades and 5 noise radii, of which grade 0.176 and radii 0.08 and 0.16 are
    # the slope and position-noise presets' own cells (kept with their 2 episodes).
    assert len(runs) == len(PAPER_PRESETS) + 8 + 5 - 3
    md = (tmp_path / "rep" / "report.md").read_text()
    for preset in PAPER_PRESETS[1:]:
        assert f"| scripted | {preset} | 2 |" in md
    assert "| scripted | slope:grade=0.3 | 1 |" in md
    assert (tmp_path / "rep" / "figures" / "sweeps.png").exists()
    assert (tmp_path / "rep" / "report.pdf").stat().st_size > 10_000


def test_render_writes_an_animated_gif(tmp_path):
    from PIL import Image

    out = tmp_path / "clip.gif"
    result = CliRunner().invoke(app, ["render", "scripted", "--out", str(out), "--width", "96", "--height", "72",
                                      "--fps", "5"])
    assert result.exit_code == 0, result.output
    assert "episode 0: success" in result.output
    with Image.open(out) as gif:
        assert gif.n_frames > 20 and gif.size == (96, 72)
    bad = CliRunner().invoke(app, ["render", "scripted", "--fps", "0", "--out", str(out)])
    assert bad.exit_code == 2 and "--fps must be a positive integer, got 0" in bad.output


def test_performance_row_is_the_lowest_seeds_cell_when_a_store_holds_two(tmp_path):
    """A policy evaluated on two seeds (1,000 episodes of seed 0, then 500 held out on seed 1): the
    performance table shows seed 0's cell, as the sensitivity table's first row does (it showed
    the last one loaded, seed 1's)."""
    from cranebench.report import load_store, performance_rows

    rng = np.random.default_rng(5)
    held_out = _store(tmp_path, "A", "nominal", [], _records(30, 20, rng, 20.0), traj=False)
    (tmp_path / "A" / "nominal" / "seed0").rename(tmp_path / "A" / "nominal" / "seed1")
    first = _store(tmp_path, "A", "nominal", [], _records(60, 57, rng, 20.0), traj=False)
    header, rows = performance_rows(load_store(tmp_path), "A", tmp_path / "nopolicies")
    assert [r[:3] for r in rows] == [["A", 60, f"{100 * first['success'].mean():.1f}%"]]
    assert len(held_out) == 30


def test_training_origin_and_steps_of_a_demonstration_initialized_policy(tmp_path, store):
    from cranebench.report import load_store, performance_rows, training_origins

    frames, out, _ = store
    for name, init, energy, lesson in (("A", "scripted", False, 41), ("B", "none", True, 0)):
        run = tmp_path / name
        run.mkdir()
        (run / "config.json").write_text(json.dumps({"config": {
            "init": init, "energy": energy, "seed": 3, "start_lesson": lesson, "energy_scale_J": 3000.0,
            "energy_exponent": 1.0, "shaping_weight": 0.0 if energy else 0.02,
            **({"demo_profile": "fast", "lesson_mix": 0.5, "lesson_mix_from": 8, "gamma": 0.99} if init == "scripted"
               else {})}}))
        (run / "metadata.json").write_text(json.dumps({"steps": 2_000_000, "wall_time_s": 1200.0, "n_lessons": 42,
                                                       "demo_samples": 170_000 if init == "scripted" else 0}))
    lines = training_origins(tmp_path, ["A", "B", "scripted"])
    assert lines == [
        "A: behaviour clone of the scripted controller (fast profile), then PPO on the full task, rehearsing "
        "lessons 8+ in 50% of episodes, gamma 0.99; no energy term; seed 3; 2,000,000 PPO steps in 20 min",
        "B: PPO from random weights through the curriculum from lesson 0, gamma 0.995; success reward / "
        "(1 + E / 3 kJ)^1, no shaping; seed 3; 2,000,000 PPO steps in 20 min",
    ]
    header, rows = performance_rows(load_store(out.parent), "A", tmp_path)
    steps = {r[0]: r[header.index("training steps")] for r in rows}
    assert steps == {"A": "2,000,000 + 170,000 demo", "B": "2,000,000"}
    meta = json.loads((tmp_path / "A" / "metadata.json").read_text())
    (tmp_path / "A" / "metadata.json").write_text(json.dumps({**meta, "steps": 600_000, "run_steps": 1_007_616}))
    assert training_origins(tmp_path, ["A"])[0].endswith(
        "seed 3; the best checkpoint at 600,000 of a 1,007,616-step run (20 min)")
    (tmp_path / "A" / "metadata.json").write_text(json.dumps(
        {**meta, "steps": 600_000, "run_steps": 1_007_616, "planned_steps": 5_000_000, "finished": False}))
    assert training_origins(tmp_path, ["A"])[0].endswith(  # shipped from a run that goes on
        "seed 3; the best checkpoint at 600,000 of the 1,007,616 steps trained so far (20 min) of a 5,000,000-step run")
    (tmp_path / "A" / "metadata.json").write_text(json.dumps(
        {**meta, "steps": 1_007_616, "run_steps": 1_007_616, "checkpoint": "last"}))
    assert training_origins(tmp_path, ["A"])[0].endswith("seed 3; the last weights of a 1,007,616-step run (20 min)")
    cfg = json.loads((tmp_path / "A" / "config.json").read_text())
    cfg["config"]["randomize"] = ["position-noise:radius_m=0:0.16", "slope.grade=0:0.2"]
    (tmp_path / "A" / "config.json").write_text(json.dumps(cfg))
    assert ("gamma 0.99, randomized per episode: position-noise:radius_m=0:0.16, slope.grade=0:0.2; no energy term"
            in training_origins(tmp_path, ["A"])[0])
    cfg["config"].update(success_time_scale_s=3.0, shaping_weight=0.0)
    (tmp_path / "A" / "config.json").write_text(json.dumps(cfg))
    assert "; no energy term, success reward x exp(-t / 3 s), no shaping; seed 3" in training_origins(tmp_path, ["A"])[0]
    cfg["config"].update(init="policy", demo_policy="T-seed2")
    (tmp_path / "A" / "config.json").write_text(json.dumps(cfg))
    assert training_origins(tmp_path, ["A"])[0].startswith(
        "A: behaviour clone of the trained policy T-seed2, then PPO on the full task, rehearsing lessons 8+")


def test_curves_plots_run_folders_and_rejects_a_folder_without_a_log(tmp_path):
    run = tmp_path / "A"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"config": {"energy": False}}))
    pd.DataFrame({"steps": [0, 1000, 2000], "success_rate": [0.0, 0.2, 0.5],
                  "plane_height_m": [3.8, 3.7, 3.6]}).to_csv(run / "train_log.csv", index=False)
    out = tmp_path / "curves.png"
    result = CliRunner().invoke(app, ["curves", str(run), "--out", str(out)])
    assert result.exit_code == 0 and out.stat().st_size > 1000
    result = CliRunner().invoke(app, ["curves", str(run), str(tmp_path / "none")])
    assert result.exit_code == 2 and "no train_log.csv" in result.output and "Traceback" not in result.output


# -- figures, captions, labels and the HTML report (issue 14, "Figures and tables") -----------
NEW_FIGURES = ("energy.png", "energy_conditions.png", "tip_profiles.png", "failure_map.png", "grasp_posture.png")


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    """A real store: scripted and random, 3 episodes nominal and 3 under the slope preset."""
    from cranebench.evaluation import evaluate

    root = tmp_path_factory.mktemp("tiny")
    for policy in ("scripted", "random"):
        for perturb in ((), ("slope",)):
            evaluate(policy, perturb, episodes=3, workers=1, results_dir=root / "results")
    out = root / "report"
    written = build_report(root / "results", out, fmt="all", policies_dir=root / "nopolicies", render=False)
    return out, written


def _figures(md):
    return re.findall(r"^!\[[^\]]*\]\((figures/[^)]+)\)$", md, flags=re.M)


def _assert_every_figure_has_a_caption(md):
    lines = md.splitlines()
    figures = [i for i, line in enumerate(lines) if line.startswith("![")]
    assert figures
    for i in figures:
        following = next(line for line in lines[i + 1:] if line.strip())
        assert re.match(r"Figure \d+\.\d+[a-z]?\. \S", following), (lines[i], following)


def test_new_figures_of_a_tiny_store_exist_and_are_not_empty(tiny_store):
    out, written = tiny_store
    assert set(written) == {"md", "pdf", "html"}
    md = (out / "report.md").read_text()
    referenced = set(_figures(md))
    for name in NEW_FIGURES:
        assert f"figures/{name}" in referenced, name
        assert (out / "figures" / name).stat().st_size > 5000, name
    # Random never grasps: the captions say which policy has no row or no grasp, not an empty panel.
    assert "No grasp in any nominal episode of random." in md
    assert "No successful nominal cycle, so no row: random." in md
    assert '"five consecutive cycles" are here five episodes' in md


def test_every_figure_in_the_report_has_a_caption(tiny_store, store):
    for out in (tiny_store[0], store[1]):
        md = (out / "report.md").read_text()
        _assert_every_figure_has_a_caption(md)
        for fig in _figures(md):
            assert (out / fig).stat().st_size > 5000


def test_pdf_holds_the_captions(tiny_store):
    from pypdf import PdfReader

    out, written = tiny_store
    text = " ".join(p.extract_text() for p in PdfReader(written["pdf"]).pages)
    md = (out / "report.md").read_text()
    for n in re.findall(r"^(Figure \d+\.\d+)\.", md, flags=re.M):
        assert n in text


def test_html_holds_every_figure_inline(tiny_store):
    out, written = tiny_store
    html = written["html"].read_text()
    md = (out / "report.md").read_text()
    assert html.startswith("<!DOCTYPE html>") and 'src="figures/' not in html
    figures = _figures(md)
    assert html.count("data:image/png;base64,") == len(figures)
    for fig in figures:
        assert base64.b64encode((out / fig).read_bytes()).decode("ascii") in html
    assert html.count('<p class="caption">') == len(figures)
    assert "<table>" in html and "Sensitivity" in html


def test_formats(tmp_path, tiny_store):
    out, _ = tiny_store
    results = out.parent / "results"
    assert set(build_report(results, tmp_path / "h", fmt="html", render=False)) == {"html"}
    assert not (tmp_path / "h" / "report.md").exists() and (tmp_path / "h" / "report.html").exists()
    assert set(build_report(results, tmp_path / "b", fmt="both", render=False)) == {"md", "pdf"}
    assert not (tmp_path / "b" / "report.html").exists()
    assert set(build_report(results, tmp_path / "m", fmt="md", render=False)) == {"md"}
    with pytest.raises(ReportError, match="format must be md, pdf, html, both .* or all"):
        build_report(results, tmp_path / "x", fmt="docx")


def test_condition_labels_are_what_a_user_types(tiny_store, store):
    from cranebench.evaluation import condition_key
    from cranebench.perturbations import parse_spec
    from cranebench.report import condition_label

    def label(*specs):
        perts = tuple(p for spec in specs for p in parse_spec(spec))
        manifest = {"perturbations": [{"kind": p.kind, **p.params()} for p in perts]}
        return condition_label(condition_key(perts), manifest)

    assert label() == "nominal"
    assert label("slope") == "slope"
    assert label("slope:grade=0.176") == "slope"  # the preset's value
    assert label("slope:grade=0.25") == "slope:grade=0.25"
    assert label("slope:grade=0.25,heading_deg=90") == "slope:grade=0.25,heading_deg=90"
    assert label("mass:scale=1.1") == "mass:scale=1.1"
    assert label("position-noise-2r") == "position-noise-2r"
    assert label("slope:grade=0.25", "mass") == "slope:grade=0.25 + mass"
    for out in (tiny_store[0], store[1]):
        md = (out / "report.md").read_text()
        assert "_grade=" not in md and "heading_deg=0.0" not in md
    md = (tiny_store[0] / "report.md").read_text()
    assert "| scripted | slope | 3 |" in md and "| random | slope | 3 |" in md
    assert "(nominal and slope)" in md  # the failure map's rows, named as presets


def _frame(n, k, rng):
    return _records(n, k, rng, 10.0)


def test_sensitivity_table_follows_the_papers_order_with_a_nominal_row(tmp_path):
    from cranebench.evaluation import condition_key
    from cranebench.perturbations import parse_spec

    rng = np.random.default_rng(1)
    order = ["nominal", "dynamic-vehicle", "slope", "position-noise-1r", "position-noise-2r", "orientation-noise",
             "mass", "mass:scale=1.1", "slope:grade=0.05", "slope:grade=0.25"]
    for spec in reversed(order):  # written in another order than the table's
        perts = () if spec == "nominal" else parse_spec(spec)
        _store(tmp_path / "s", "A", condition_key(perts), [{"kind": p.kind, **p.params()} for p in perts],
               _frame(20, 15, rng), traj=False)
    build_report(tmp_path / "s", tmp_path / "r", fmt="md", policies_dir=tmp_path / "none", render=False)
    md = (tmp_path / "r" / "report.md").read_text()
    table = md.split("## 2. Sensitivity")[1].split("## 3.")[0]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in table.splitlines() if line.startswith("| A |")]
    assert [r[1] for r in rows] == order
    nominal = rows[0]
    assert nominal[4] == "reference" and re.match(r"\d+\.\d\d \[", nominal[8]) and re.match(r"\d+\.\d \[", nominal[9])
    assert all(re.match(r"\d+\.\d\d \[", r[8]) and re.match(r"\d+\.\d \[", r[9]) for r in rows)  # time and energy
    assert "over the 9 tests of this table" in md  # nominal rows are not tested against themselves


def test_learning_curves_for_every_run_and_success_only_without_a_curriculum(tmp_path, store):
    from cranebench.report import fig_learning_panels, learning_runs

    _, out, _ = store
    policies = tmp_path / "policies"
    steps = np.arange(1, 41) * 1000
    for name, lessons, seed in (("A", np.minimum(steps // 8000, 4), 0), ("A-seed1", np.full(40, 41), 1),
                                ("B", np.full(40, 41), 2), ("unrelated", np.full(40, 41), 3)):
        run = policies / name
        run.mkdir(parents=True)
        pd.DataFrame({"steps": steps, "success_rate": np.linspace(0, 1, 40), "lesson": lessons,
                      "plane_height_m": 0.0}).to_csv(run / "train_log.csv", index=False)
        (run / "config.json").write_text(json.dumps({"config": {"seed": seed, "energy": name == "B"}}))
        (run / ("metadata.json" if name != "A-seed1" else "checkpoint.json")).write_text(json.dumps({"n_lessons": 42}))
    runs = learning_runs(policies, ["A", "B"])
    assert [r.name for r in runs] == ["A", "A-seed1", "B"]  # each policy's folder and its seeds
    infos = fig_learning_panels(runs, tmp_path / "learning.png")
    assert [(i["name"], i["curriculum"]) for i in infos] == [("A", True), ("A-seed1", False), ("B", False)]
    assert infos[0]["note"] == "lessons 0 to 4"
    assert infos[1]["note"] == "no curriculum: lesson 41 throughout (the full task)"  # n_lessons from the checkpoint
    assert (tmp_path / "learning.png").stat().st_size > 5000
    build_report(out.parent, tmp_path / "r", fmt="md", policies_dir=policies, render=False)
    md = (tmp_path / "r" / "report.md").read_text()
    caption = next(line for line in md.splitlines() if line.startswith("Figure 5.1."))
    assert "Training curves of A, A-seed1 and B" in caption
    assert "Right axis: the curriculum lesson of A." in caption
    assert "A-seed1 and B had no curriculum" in caption and "success only" in caption


def test_the_curriculum_table_gives_the_steps_to_each_lesson_and_to_full_task_success(tmp_path):
    from cranebench.report import curriculum_rows

    run = tmp_path / "T-seed1"
    run.mkdir()
    steps = np.arange(1, 41) * 1000
    pd.DataFrame({"steps": steps, "wall_time_s": steps / 100.0, "success_rate": 0.5,
                  "lesson": np.minimum(steps // 8000, 4)}).to_csv(run / "train_log.csv", index=False)
    pd.DataFrame({"steps": [10000, 20000, 30000, 40000, 50000], "wall_time_s": [100, 200, 300, 400, 500],
                  "episodes": 20, "success_rate": [0.0, 0.2, 0.6, 0.55, 0.6],
                  "mean_cycle_time_s": [0.0, 9.0, 6.0, 5.0, 5.5]}).to_csv(run / "eval_log.csv", index=False)
    (run / "metadata.json").write_text(json.dumps({"n_lessons": 42}))
    flat = tmp_path / "F"
    flat.mkdir()
    pd.DataFrame({"steps": steps, "success_rate": 0.5, "lesson": 41}).to_csv(flat / "train_log.csv", index=False)
    header, rows = curriculum_rows([run, flat])
    assert header[2:10] == ["lesson 1", "lesson 2", "lesson 3", "lesson 5", "lesson 10", "lesson 20", "lesson 30",
                            "lesson 41"]
    assert rows == [["T-seed1", "0.04M (7 min)", "0.01M (1 min)", "0.02M (3 min)", "0.02M (4 min)", "-", "-", "-",
                     "-", "-", "0.02M (3 min)", "0.03M (5 min)", "-", "60% at 0.05M (20)"]]  # no row for F
    # The best is the one training keeps in best/: the highest success, then the shorter cycle (5.5 s at 50k).


@pytest.fixture(scope="module")
def seed_store(tmp_path_factory):
    """Recipe X with three training seeds (9, 8 and 10 of 10 nominal successes, and a slope run each),
    recipe A with two (the default reference), Y with one, and a policy X outside any recipe."""
    root = tmp_path_factory.mktemp("seeds")
    rng = np.random.default_rng(2)
    slope = [{"kind": "slope", "grade": 0.176, "heading_deg": 0.0}]
    frames = {}
    for policy, k, kj in (("X-seed1", 9, 10.0), ("X-seed2", 8, 12.0), ("X-seed3", 10, 11.0), ("A-seed1", 10, 20.0),
                          ("A-seed2", 9, 22.0), ("Y-seed1", 7, 5.0), ("X", 2, 5.0)):
        frames[(policy, "nominal")] = _store(root, policy, "nominal", [], _records(10, k, rng, kj), traj=False)
    for policy, k in (("X-seed1", 6), ("X-seed2", 8), ("X-seed3", 3)):
        frames[(policy, "slope")] = _store(root, policy, "slope_grade=0.176_heading_deg=0.0", slope,
                                           _records(10, k, rng, 10.0), traj=False)
    written = build_report(root, root / "report", fmt="md", policies_dir=root / "none", render=False)
    return frames, (root / "report" / "report.md").read_text(), written


def test_recipes_over_training_seeds_aggregate_seed_success_with_a_t_interval(seed_store):
    frames, md, written = seed_store
    table = md.split("### Recipes over training seeds")[1].split("## 3.")[0]
    assert md.index("Table 2. Success") < md.index("### Recipes over training seeds")  # right after Table 2
    assert "Table 3. Recipes over training seeds" in table and "Student t" in table
    row = _row(table, ["X", "nominal"])
    assert row[2:6] == ["3", "90.0 / 80.0 / 100.0%", "90.0 [65.2, 114.8]", "80.0-100.0%"]  # 0.9 +- 0.2484
    assert row[6] == "reference"
    energies = [frames[(f"X-seed{k}", "nominal")] for k in (1, 2, 3)]
    energies = [f.loc[f["success"], "energy_q1_q4_J"].mean() for f in energies]
    assert row[8] == "{:.1f} [{:.1f}, {:.1f}]".format(*mean_interval(np.array(energies) / 1e3))
    ref = np.mean([f.loc[f["success"], "energy_q1_q4_J"].mean()
                   for f in (frames[("A-seed1", "nominal")], frames[("A-seed2", "nominal")])])
    assert row[9] == f"{np.mean(energies) / ref:.2f}"  # the reference is recipe A, not the policy A-seed1
    retention = [retention_score_interval(frames[(f"X-seed{k}", "slope")]["success"].to_numpy(),
                                          frames[(f"X-seed{k}", "nominal")]["success"].to_numpy())[0]
                 for k in (1, 2, 3)]
    assert _row(table, ["X", "slope"])[6] == "{:.1f} [{:.1f}, {:.1f}]".format(
        *mean_interval(100 * np.array(retention)))
    assert _row(table, ["A", "nominal"])[2] == "2"
    # One seed is no aggregate, and X (no -seed<k>) is not one of X's seeds.
    assert not re.search(r"^\| Y \|", table, flags=re.M)
    assert re.findall(r"^\| (\w+) \| (\w+) \|", table, flags=re.M)[1:] == [("A", "nominal"), ("X", "nominal"),
                                                                         ("X", "slope")]
    saved = json.loads(written["recipes"].read_text())
    assert saved["method"] == "Student t over training seeds, n-1 df" and saved["reference"] == "A"
    x = next(r for r in saved["rows"] if r["recipe"] == "X" and r["condition"] == "nominal")
    assert x["policies"] == ["X-seed1", "X-seed2", "X-seed3"] and x["training_seeds"] == [1, 2, 3]
    assert x["success"]["per_seed"] == [0.9, 0.8, 1.0] and x["success"]["mean"] == pytest.approx(0.9)
    assert x["success"]["high"] - x["success"]["mean"] == pytest.approx(4.302653 * 0.1 / math.sqrt(3), abs=1e-5)
    assert x["retention"] is None
    assert {r["recipe"] for r in saved["rows"]} == {"A", "X"}


def test_no_recipe_table_without_two_seeds_of_a_recipe(store):
    _, out, written = store
    md = (out / "report.md").read_text()
    assert "Recipes over training seeds" not in md and "recipes" not in written
    assert "Table 3. Boom-tip kinematics" in md  # the tables after it keep their numbers


def test_seed_policies_are_compared_with_their_recipes_paper_counterpart():
    from cranebench.report import _paper_retention, paper_counterpart

    assert paper_counterpart("A-seed2") == "A"
    assert paper_counterpart("E-seed1") == "D"  # the energy recipe against the paper's best energy policy
    assert paper_counterpart("scripted") == "scripted"
    assert _paper_retention("E-seed3", "dynamic-vehicle") == "D: 42%"
    assert _paper_retention("scripted", "dynamic-vehicle") == "-"


def test_sweep_curves_gather_one_parameter_and_keep_episode_counts(store):
    from cranebench.report import load_store, param_label, sweep_curves

    frames, out, _ = store
    curves = sweep_curves(load_store(out.parent))
    # The slope preset (50 episodes at grade 0.176) joins the 20-episode sweep over grade; the
    # heading, equal in all, does not make a curve.
    assert list(curves) == [("slope", "grade")]
    pts = curves[("slope", "grade")]["A"]
    assert [(v, n) for v, _, n in pts] == [(0.0, 20), (0.1, 20), (0.176, 50), (0.2, 20)]
    assert [k for _, k, _ in pts] == [20, 16, 25, 12]
    assert param_label("slope", "grade") == "slope grade (rise over run)"
    assert param_label("position-noise", "radius_m") == "position-noise radius_m (m)"
    assert param_label("dynamic-vehicle", "soil_damping_N_s_m") == "dynamic-vehicle soil_damping_N_s_m (N s/m)"
    assert param_label("mass", "scale") == "mass scale (factor)"


def test_input_probes_get_their_own_section_and_stay_out_of_the_condition_tables(tmp_path):
    """A probe's cells (one observation offset each) are drawn as a heat map and ranked in section
    10, from the store alone; the sensitivity table keeps the real conditions only."""
    cue = "cranebench.probe:LogHeightCue"
    res = CliRunner().invoke(app, ["probe", cue, "--channels", "dq5,log_z", "--offsets=-2,2", "--episodes", "4",
                                   "--workers", "1", "--results", str(tmp_path / "r"), "--out", str(tmp_path / "p.png")])
    assert res.exit_code == 0, res.output
    build_report(tmp_path / "r", tmp_path / "out", fmt="md", policies_dir=tmp_path / "nopolicies")
    md = (tmp_path / "out" / "report.md").read_text()
    probes = md[md.index("## 10. Input probes"):md.index("## 11. Reproducibility")]
    assert (tmp_path / "out" / "figures" / "probe_1.png").stat().st_size > 10_000
    rows = [line for line in probes.splitlines() if line.startswith("| log_z") or line.startswith("| dq5")]
    assert rows[0].startswith("| log_z") and "| 0/4 |" in rows[0]  # the cue: the raw height is what it reads
    assert rows[1].startswith("| dq5") and "| 4/4 |" in rows[1] and "+0.0 pts" in rows[1]
    sensitivity = md[md.index("## 2. Sensitivity"):md.index("## 3.")]
    assert "observation-offset" not in sensitivity


def test_the_pdf_puts_wide_tables_on_landscape_pages_with_their_captions():
    """A table of 8 or more columns overflowed a portrait A4 page (its right columns cut off)."""
    from cranebench.report import WIDE_TABLE_COLUMNS, _html_body, _landscape_wide_tables

    def table(n, caption):
        return ("| " + " | ".join(f"c{i}" for i in range(n)) + " |\n|" + "---|" * n + "\n| "
                + " | ".join("x" * n) + f" |\n\n{caption}\n\n")

    html = _landscape_wide_tables(_html_body(table(WIDE_TABLE_COLUMNS - 1, "Table 2. Narrow.")
                                             + table(WIDE_TABLE_COLUMNS, "Table 3. Wide.")))
    assert html.count('<div class="wide">') == 1
    wide = html[html.index('<div class="wide">'):]
    assert "<th>c7</th>" in wide and wide.rstrip().endswith("<p>Table 3. Wide.</p></div>")
    assert "Table 2. Narrow." not in wide


def test_figures_split_into_chunks_of_about_equal_size():
    from cranebench.report import _chunks

    assert [len(c) for c in _chunks(list(range(11)), 9)] == [6, 5]  # not 9 panels and then 2
    assert [len(c) for c in _chunks(list(range(9)), 9)] == [9] and _chunks([], 6) == [[]]
    assert sum(_chunks(list(range(13)), 6), []) == list(range(13))


def test_a_policy_started_from_another_counts_the_training_of_its_whole_lineage(tmp_path, store):
    """A run from another's weights (init=weights) or its clone (init=policy) needs that run's
    training too: the report names each run it started from and adds their steps and minutes."""
    from cranebench.report import load_store, performance_rows, training_lineage, training_origins

    frames, out, _ = store
    runs = {"P": ({"init": "scripted", "demo_profile": "fast"}, 600_000, 1200.0, 170_000),
            "C": ({"init": "weights", "demo_policy": "P", "aim_depth_m": 0.045}, 400_000, 600.0, 0),
            "A": ({"init": "weights", "demo_policy": str(tmp_path / "runs" / "C")}, 200_000, 300.0, 0)}
    for name, (cfg, steps, wall, demo) in runs.items():
        run = tmp_path / ("runs" if name == "C" else "") / name
        run.mkdir(parents=True)
        (run / "config.json").write_text(json.dumps({"config": {**cfg, "seed": 1, "start_lesson": 41}}))
        (run / "metadata.json").write_text(json.dumps({"steps": steps, "wall_time_s": wall, "n_lessons": 42,
                                                       "demo_samples": demo}))
    assert [label for label, _, _ in training_lineage(tmp_path, "A")] == ["A", str(tmp_path / "runs" / "C"), "P"]
    line = training_origins(tmp_path, ["A"])[0]
    assert line.endswith(f"seed 1; 200,000 PPO steps in 5 min; started from {tmp_path / 'runs' / 'C'} (400,000 steps, "
                         "10 min) <- P (600,000 steps, 20 min): 1,200,000 PPO steps in 35 min in all and 170,000 "
                         "demonstration samples"), line
    header, rows = performance_rows(load_store(out.parent), "A", tmp_path)
    assert {r[0]: r[header.index("training steps")] for r in rows}["A"] == "1,200,000 over 3 runs + 170,000 demo"
    # A parent that is nowhere to be found ends the lineage, and the totals say they are partial.
    (tmp_path / "P" / "config.json").write_text(json.dumps({"config": {"init": "weights", "demo_policy": "gone"}}))
    assert training_origins(tmp_path, ["A"])[0].endswith(
        "<- P (600,000 steps, 20 min) <- gone (not found): 1,200,000 PPO steps in 35 min in all and 170,000 "
        "demonstration samples, and more not found")
    header, rows = performance_rows(load_store(out.parent), "A", tmp_path)
    assert {r[0]: r[header.index("training steps")] for r in rows}["A"] == "1,200,000+ over 4 runs + 170,000 demo"

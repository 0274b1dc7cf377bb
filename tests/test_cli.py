"""The command line's argument errors: one clear line, exit code 2, no traceback, and nothing written."""

import dataclasses
import json
import subprocess
import sys

import pandas as pd
import pytest
from typer.testing import CliRunner

import cranebench.policies
from cranebench.cli import app
from cranebench.training import TrainConfig

runner = CliRunner()


@pytest.mark.parametrize("args,message", [
    (["eval", "nosuchpolicy"], "unknown policy 'nosuchpolicy'; valid: scripted, random"),
    (["eval", "scripted", "--perturb", "wobble"], "unknown perturbation 'wobble'; valid presets and kinds:"),
    (["eval", "scripted", "--episodes", "0"], "--episodes must be an integer >= 1, got 0"),
    (["eval", "scripted", "--perturb", "position-noise:radius_m=-1"], "radius_m must be a finite number >= 0, got -1.0"),
    (["eval", "scripted", "--sweep", "slope:grade=0,0.1,...,-1"], "needs b != a and z beyond a"),
    (["eval", "scripted", "--sweep", "slope:grade=0,0.1,...,0.05"],
     "--sweep 'slope:grade=0,0.1,...,0.05' gives a single value (0); a sweep needs two or more"),
    (["eval", "scripted", "--seed", "-1"], "--seed must be an integer >= 0, got -1"),
    (["demo", "--seed", "-1"], "--seed must be an integer >= 0, got -1"),
    (["demo", "--episodes", "-3"], "--episodes must be a positive integer, got -3"),
])
def test_bad_input_gets_one_clear_line(args, message, tmp_path):
    result = runner.invoke(app, args + (["--results", str(tmp_path)] if args[0] == "eval" else []))
    assert result.exit_code == 2
    assert "Traceback" not in result.output
    text = " ".join(result.output.split())
    assert message in text



def test_corrupt_policy_and_malformed_preset(tmp_path, monkeypatch):
    bad = tmp_path / "broken"
    bad.mkdir()
    (bad / "model.zip").write_bytes(b"not a zip at all")
    result = runner.invoke(app, ["eval", str(bad), "--episodes", "1", "--results", str(tmp_path / "r")])
    assert result.exit_code == 2 and "is not a saved SB3 policy" in " ".join(result.output.split())
    monkeypatch.chdir(tmp_path)
    (tmp_path / "perturbations").mkdir()
    (tmp_path / "perturbations" / "mine.toml").write_text("[[perturbation]\nkind = 'slope'\n")
    result = runner.invoke(app, ["eval", "scripted", "--perturb", "mine", "--results", str(tmp_path / "r")])
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and "mine.toml: malformed TOML" in text and "line 1" in text



def test_policy_without_normalization_statistics_is_refused(tmp_path):
    import zipfile

    bare = tmp_path / "bare"
    bare.mkdir()
    with zipfile.ZipFile(bare / "model.zip", "w") as z:
        z.writestr("data", "{}")
    result = runner.invoke(app, ["eval", str(bare), "--episodes", "1", "--results", str(tmp_path / "r")])
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert f"{bare} holds no vecnormalize.pkl beside model.zip" in text
    assert not (tmp_path / "r").exists()



def test_ray_backend_without_ray_names_the_install_command(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails as if it were not installed
    for args in (["eval", "scripted", "--backend", "ray", "--episodes", "1", "--results", str(tmp_path / "r")],
                 ["train", "--seeds", "1,2", "--backend", "ray", "--steps", "64", "--policies-dir", str(tmp_path / "p")]):
        result = runner.invoke(app, args)
        text = " ".join(result.output.split())
        assert result.exit_code == 2 and "Traceback" not in result.output, result.output
        assert "--backend ray needs Ray, which is not installed: pip install 'cranebench[ray]'" in text
    assert not (tmp_path / "r").exists() and not (tmp_path / "p").exists()



def test_a_file_where_a_folder_belongs_and_an_unknown_reference(tmp_path):
    notes = tmp_path / "notes.md"
    notes.write_text("# notes\n")
    for args, message in (
        (["eval", "scripted", "--episodes", "1", "--results", str(notes)], f"--results {notes} is a file, not a folder"),
        (["report", "--results", str(tmp_path), "--out", str(notes / "sub")],
         f"--out {notes / 'sub'} lies under {notes}, a file, not a folder"),
        (["suite", "--results", str(notes)], f"--results {notes} is a file, not a folder"),
    ):
        result = runner.invoke(app, args)
        text = " ".join(result.output.split())
        assert result.exit_code == 2 and "Traceback" not in result.output and message in text, result.output
    assert notes.read_text() == "# notes\n"
    run = tmp_path / "store" / "scripted" / "nominal" / "seed0"
    run.mkdir(parents=True)
    pd.DataFrame({"episode": [0], "success": [True]}).to_parquet(run / "episodes.parquet")
    (run / "manifest.json").write_text("{}")
    result = runner.invoke(app, ["report", "--results", str(tmp_path / "store"), "--reference", "Z",
                                 "--out", str(tmp_path / "out")])
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert f"--reference 'Z' has no evaluation in {tmp_path / 'store'}; valid: scripted" in text
    assert not (tmp_path / "out").exists()



def _fake_run(root, name, steps, finished=True):
    """A run folder as training leaves it, enough for a resume to be judged (no real model)."""
    run = root / name
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"config": dataclasses.asdict(TrainConfig(name=name, steps=steps)),
                                                 "command": f"cranebench train --name {name}"}))
    (run / "checkpoint.json").write_text(json.dumps({"steps": steps, "episodes": 3, "lesson": 0}))
    (run / "metadata.json").write_text(json.dumps({"steps": steps, "finished": finished}))
    (run / "model.zip").write_bytes(b"weights")
    return run



def test_a_resume_never_writes_a_shipped_policy_and_a_finished_run_says_so(tmp_path, monkeypatch):
    from cranebench.policies import PACKAGE_POLICIES_DIR, shipped_policy

    assert shipped_policy(PACKAGE_POLICIES_DIR / "A-seed1")  # tracked by git, or no git to ask: shipped either way
    assert not shipped_policy(tmp_path / "A")
    # A repository of its own whose policies/S is tracked (shipped) and policies/U is not (a user's run).
    repo = tmp_path / "repo"
    shipped = repo / "policies"
    _fake_run(shipped, "S", 256)
    _fake_run(shipped, "U", 256)
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    subprocess.run(["git", "add", "policies/S"], cwd=repo, check=True)
    monkeypatch.setattr(cranebench.policies, "PACKAGE_POLICIES_DIR", shipped)
    _fake_run(tmp_path / "user", "A", 256, finished=False)

    def files():
        return {p: p.read_bytes() for p in sorted(tmp_path.rglob("*")) if p.is_file() and ".git" not in p.parts}

    from cranebench.training import RunFinished, check_resumable

    with pytest.raises(ValueError, match="is a policy shipped with the repository and a resume never writes it"):
        check_resumable(shipped / "S", 512)  # the library refuses too, however it is called
    with pytest.raises(RunFinished, match="is a finished run of 256 steps, at or beyond the 256 asked"):
        check_resumable(shipped / "U", 256)  # an untracked run there is a user's
    before = files()
    for args, code, message in (
        (["train", "--resume", "--steps", "1", "--policies-dir", str(tmp_path / "user")], 2,
         "--resume needs --name NAME, the run to continue"),
        (["train", "--resume", "--name", "S", "--steps", "512", "--policies-dir", str(shipped)], 2,
         f"--policies-dir {shipped} holds the shipped policies, which no command writes; train into runs/"),
        (["train", "--name", "N", "--steps", "512", "--policies-dir", str(shipped)], 2,
         f"--policies-dir {shipped} holds the shipped policies, which no command writes"),
        (["train", "--resume", "--name", "U", "--policies-dir", str(repo / "runs")], 2, "no training run to resume in"),
        (["train", "--resume", "--name", "A", "--steps", "100", "--policies-dir", str(tmp_path / "user")], 0,
         "is a run of 256 steps, at or beyond the 100 asked; nothing to do"),
        (["train", "--resume", "--name", "A", "--set", "learning_rate=0.1", "--policies-dir", str(tmp_path / "user")], 2,
         "--resume continues a run with the settings it was started with; it cannot change learning_rate"),
        (["train", "--resume", "--name", "A", "--envs", "4", "--policies-dir", str(tmp_path / "user")], 2,
         "it cannot change --envs"),
        (["train", "--resume", "--name", "A", "--vec-env", "dummy", "--set", "update_threads=1", "--steps", "100",
          "--policies-dir", str(tmp_path / "user")], 0, "is a run of 256 steps, at or beyond the 100 asked"),
        # Weight averaging changes what a run writes, not what it trains: a resume may turn it on.
        (["train", "--resume", "--name", "A", "--set", "average_from=0.75", "--steps", "100",
          "--policies-dir", str(tmp_path / "user")], 0, "is a run of 256 steps, at or beyond the 100 asked"),
        (["train", "--resume", "--name", "A", "--set", "average_from=2", "--steps", "512",
          "--policies-dir", str(tmp_path / "user")], 2, "average_from must be a fraction of the run's steps in [0, 1]"),
    ):
        result = runner.invoke(app, args)
        text = " ".join(result.output.split())
        assert result.exit_code == code and "Traceback" not in result.output and message in text, result.output
        assert files() == before



def test_help_shows_defaults_written_in_brackets():
    result = runner.invoke(app, ["train", "-h"], env={"COLUMNS": "200", "TERMINAL_WIDTH": "200"})
    text = " ".join(result.output.replace("\u2502", " ").split())
    defaults = TrainConfig()  # the help states the defaults a new run really takes
    assert result.exit_code == 0
    assert (f"Total agent steps (40-ms decisions), the soup stage's included [default: {defaults.steps:,}, the paper's "
            "budget, or the resumed run's]") in text
    assert f"A run of more than {defaults.soup_from // 1_000_000}M steps (`--set soup_from`)" in text
    assert f"Parallel environments [default: {defaults.n_envs}]" in text
    assert f"[default: {defaults.vec_env}]" in text and f"one process each (inline: this one included) [default: {defaults.workers}]" in text
    result = runner.invoke(app, ["report", "-h"], env={"COLUMNS": "200", "TERMINAL_WIDTH": "200"})
    text = " ".join(result.output.replace("\u2502", " ").split())
    assert result.exit_code == 0 and "one in the store [default: A, or the first trained policy]" in text



def test_tensorboard_without_tensorboard_installed_is_one_line(tmp_path, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "tensorboard" else real(name, *a))
    result = runner.invoke(app, ["train", "--name", "tb", "--steps", "128", "--policies-dir", str(tmp_path),
                                 "--tensorboard", str(tmp_path / "tb")])
    assert result.exit_code == 2 and "pip install tensorboard" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "tb").exists()



def test_a_bad_training_perturbation_is_one_line(tmp_path):
    for flag, spec, message in (("--perturb", "nosuch", "--perturb nosuch: unknown perturbation 'nosuch'"),
                                ("--perturb", "slope:grade=steep", "slope parameter grade must be a number"),
                                ("--randomize", "dynamic-vehicle:soil_damping_N_s_m=1e3:1e4",
                                 "recompiles the model and cannot be drawn per episode"),
                                ("--randomize", "slope:grade=0.2", "the range must be LO:HI")):
        result = runner.invoke(app, ["train", "--name", "b", "--steps", "128", "--policies-dir", str(tmp_path),
                                     flag, spec])
        text = " ".join(result.output.split())
        assert result.exit_code == 2 and message in text and "Traceback" not in result.output, result.output
    assert not (tmp_path / "b").exists()



def test_demo_profile_is_checked_in_one_line():
    bad = CliRunner().invoke(app, ["demo", "--profile", "quick", "--episodes", "1"])
    assert bad.exit_code == 2
    assert "unknown --profile 'quick'; valid: reference, fast, eco" in bad.output
    assert "Traceback" not in bad.output

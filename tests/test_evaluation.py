import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from cranebench import ENV_ID
from cranebench.cli import app
from cranebench.evaluation import EvalConfig, run_evaluation

runner = CliRunner()


def _eval(tmp_path, name, **kw):
    config = EvalConfig(policy=kw.pop("policy", "scripted"), results_dir=str(tmp_path / name), **kw)
    return run_evaluation(config)


def test_records_are_complete_and_summarized(tmp_path):
    frame = _eval(tmp_path, "a", episodes=6, workers=2, batch=3, trajectories=2)
    assert list(frame["episode"]) == list(range(6))
    for col in ("seed", "success", "termination", "cycle_time_s", "energy_q1_J", "energy_q6_J",
                "energy_q1_q4_J", "log_x_m", "log_y_m", "log_yaw_rad", "end_q4"):
        assert col in frame
    out = Path(frame.attrs["dir"])
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["policy_kind"] == "scripted" and manifest["config"]["episodes"] == 6
    summary = json.loads((out / "summary.json").read_text())
    assert summary["successes"] == int(frame["success"].sum())
    assert summary["success_ci95"][0] <= summary["success_rate"] <= summary["success_ci95"][1]
    traces = sorted((out / "trajectories").glob("*.parquet"))
    assert [t.name for t in traces] == ["episode_000000.parquet", "episode_000001.parquet"]
    tr = pd.read_parquet(traces[0])
    assert len(tr) == round(frame.loc[0, "cycle_time_s"] / 0.02)  # every 20 ms time step
    pd.testing.assert_frame_equal(frame, pd.read_parquet(out / "episodes.parquet"))


def test_same_command_same_records(tmp_path):
    a = _eval(tmp_path, "a", episodes=4, workers=2, batch=2, perturb=("position-noise-2r",))
    b = _eval(tmp_path, "b", episodes=4, workers=1, batch=4, perturb=("position-noise-2r",))
    pd.testing.assert_frame_equal(a, b)


def test_retention_against_the_nominal_run(tmp_path):
    from cranebench.stats import (
        MCNEMAR,
        MEAN_T,
        RETENTION_SCORE,
        mcnemar_exact,
        mean_interval,
        retention_score_interval,
        wilson_interval,
    )
    from cranebench.store import read_metadata

    nominal = _eval(tmp_path, "r", episodes=4, workers=1)
    frame = _eval(tmp_path, "r", episodes=4, workers=1, perturb=("mass",))
    s = frame.attrs["summary"]
    assert s["paired_episodes"] == 4
    assert 0.0 <= s["retention_ci95"][0] <= s["retention"] <= s["retention_ci95"][1]
    # summary.json names each interval's method, resample count and seed, and they reproduce it.
    stored = json.loads((Path(frame.attrs["dir"]) / "summary.json").read_text())
    ret = stored["intervals"]["retention_ci95"]
    assert ret["method"] == RETENTION_SCORE and ret["resamples"] is None and ret["seed"] is None
    _, lo, hi = retention_score_interval(frame["success"].to_numpy(), nominal["success"].to_numpy(), level=ret["level"])
    assert [lo, hi] == stored["retention_ci95"]
    assert stored["mcnemar_p"] == mcnemar_exact(frame["success"], nominal["success"])
    assert stored["tests"]["mcnemar_p"]["method"] == MCNEMAR
    wil = stored["intervals"]["success_ci95"]
    assert wil["method"] == "wilson score interval" and wil["resamples"] is None and wil["seed"] is None
    assert list(wilson_interval(stored["successes"], 4)) == stored["success_ci95"]
    # Cycle time and energy: t intervals over the successful cycles.
    ok = frame[frame["success"]]
    for key, column in (("cycle_time_ci95_s", "cycle_time_s"), ("energy_q1_q4_ci95_J", "energy_q1_q4_J")):
        assert stored["intervals"][key] == {"method": MEAN_T, "over": "successful cycles", "level": 0.95,
                                            "resamples": None, "seed": None}
        np.testing.assert_equal(stored[key], list(mean_interval(ok[column].to_numpy())[1:]))
    # Each Parquet file says whose records it holds, so stores concatenate.
    paths = [Path(f.attrs["dir"]) / "episodes.parquet" for f in (nominal, frame)]
    both = pd.concat([pd.read_parquet(p) for p in paths])
    assert set(both["policy"]) == {"scripted"} and set(both["env_id"]) == {ENV_ID} and set(both["base_seed"]) == {0}
    assert both.groupby("condition").size().to_dict() == {"nominal": 4, Path(frame.attrs["dir"]).parent.name: 4}
    meta = read_metadata(paths[1])
    assert meta["policy"] == "scripted" and meta["condition"] == Path(frame.attrs["dir"]).parent.name
    assert meta["seed"] == 0 and meta["env_id"] == ENV_ID and len(meta["provenance"]["env_source_sha256"]) == 64


def test_a_smaller_request_is_answered_from_the_store(tmp_path):
    big = _eval(tmp_path, "s", episodes=3, workers=1, trajectories=1)
    out = Path(big.attrs["dir"])

    def files():
        return {p.relative_to(out): (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(out.rglob("*")) if p.is_file()}

    before = files()
    result = runner.invoke(app, ["eval", "scripted", "--episodes", "2", "--workers", "1", "--results", str(tmp_path / "s")])
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "answered from the store, which holds 3 episodes of this condition: the first 2 are shown" in text
    assert files() == before  # episodes.parquet, summary.json, manifest.json: as they were
    small = _eval(tmp_path, "s", episodes=2, workers=1)
    assert small.attrs["from_store"] and small.attrs["summary"]["episodes"] == 2
    pd.testing.assert_frame_equal(small, big.iloc[:2])
    assert files() == before
    assert len(pd.read_parquet(out / "episodes.parquet")) == 3


def test_manifest_records_provenance_and_a_changed_env_is_refused(tmp_path):
    import shutil

    from cranebench import store

    out = Path(_eval(tmp_path, "p", episodes=1, workers=1).attrs["dir"])
    manifest_path = out / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    prov = manifest["provenance"]
    assert {"env.py", "model.py", "perturbations.py", "controllers.py"} <= set(prov["env_sources"])
    assert "assets/forwarder/forwarder.xml" in prov["model_files"]
    for key in ("mujoco", "gymnasium", "stable_baselines3", "torch", "numpy", "python", "platform"):
        assert prov[key], key
    assert prov["git_commit"] is None or (len(prov["git_commit"]) == 40 and prov["git_dirty"] in (True, False))
    assert store.provenance() is store.provenance()  # once per process
    # The env source hash is over the listed files' bytes: one changed byte in a copy changes it.
    copy = tmp_path / "pkg"
    for name in prov["env_sources"]:
        (copy / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(store.PACKAGE_DIR / name, copy / name)
    assert store._files_sha256([copy / n for n in prov["env_sources"]], copy) == prov["env_source_sha256"]
    (copy / "env.py").write_bytes((copy / "env.py").read_bytes() + b"#")
    assert store._files_sha256([copy / n for n in prov["env_sources"]], copy) != prov["env_source_sha256"]
    # A resume under another env source, model or MuJoCo is refused, and nothing is lost.
    original = manifest_path.read_bytes()
    for key, words in (("env_source_sha256", "env source hash"), ("model_sha256", "model hash"),
                       ("mujoco", "mujoco version")):
        changed = json.loads(original)
        changed["provenance"][key] = "0.0.1" if key == "mujoco" else "f" * 64
        manifest_path.write_text(json.dumps(changed))
        result = runner.invoke(app, ["eval", "scripted", "--episodes", "2", "--results", str(tmp_path / "p")])
        text = " ".join(result.output.split())
        assert result.exit_code == 2 and "Traceback" not in result.output
        assert f"holds results with a different {words} (stored" in text, text
        assert json.loads(manifest_path.read_text()) == changed
        assert len((out / "episodes.jsonl").read_text().splitlines()) == 1


def test_killed_evaluation_resumes_without_rerunning(tmp_path):
    results = tmp_path / "kill"
    cmd = [sys.executable, "-m", "cranebench.cli", "eval", "scripted", "--episodes", "16",
           "--workers", "1", "--batch", "2", "--results", str(results)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    log = results / "scripted" / "nominal" / "seed0" / "episodes.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline:
        if log.exists() and len(log.read_text().splitlines()) >= 4:
            break
        time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    kept = [json.loads(line) for line in log.read_text().splitlines()]
    assert 4 <= len(kept) < 16
    # Mark the kept records: a rerun that recomputed them would overwrite the mark.
    for r in kept:
        r["cycle_time_s"] = -1.0
    log.write_text("".join(json.dumps(r) + "\n" for r in kept) + '{"episode": 99, "succ')  # torn line
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    frame = pd.read_parquet(log.parent / "episodes.parquet")
    assert sorted(frame["episode"]) == list(range(16))
    marked = frame[frame["cycle_time_s"] == -1.0]
    assert sorted(marked["episode"]) == sorted(r["episode"] for r in kept)


def test_existing_results_are_kept_when_the_policy_changes(tmp_path):
    out = _eval(tmp_path, "h", episodes=2, workers=1)
    manifest = Path(out.attrs["dir"]) / "manifest.json"
    data = json.loads(manifest.read_text())
    data["policy_sha256"] = "something else"
    manifest.write_text(json.dumps(data))
    result = runner.invoke(app, ["eval", "scripted", "--episodes", "2", "--results", str(tmp_path / "h")])
    assert result.exit_code == 2 and "holds results with a different policy_sha256" in " ".join(result.output.split())
    assert len((Path(out.attrs["dir"]) / "episodes.jsonl").read_text().splitlines()) == 2


def test_results_of_another_env_version_are_not_mixed(tmp_path):
    out = _eval(tmp_path, "v", episodes=2, workers=1)
    manifest = Path(out.attrs["dir"]) / "manifest.json"
    data = json.loads(manifest.read_text())
    assert data["env_id"] == "cranebench/CraneGrasp-v1"
    data["env_id"] = "cranebench/CraneGrasp-v0"
    manifest.write_text(json.dumps(data))
    result = runner.invoke(app, ["eval", "scripted", "--episodes", "3", "--results", str(tmp_path / "v")])
    assert result.exit_code == 2 and "holds results with a different env_id" in " ".join(result.output.split())
    assert len((Path(out.attrs["dir"]) / "episodes.jsonl").read_text().splitlines()) == 2


def test_python_api_matches_the_store(tmp_path):
    import cranebench

    frame = cranebench.evaluate("random", perturb="mass", episodes=2, results_dir=tmp_path)
    assert list(frame["episode"]) == [0, 1]
    assert frame.attrs["summary"]["episodes"] == 2
    assert (Path(frame.attrs["dir"]) / "episodes.parquet").exists()


def _session_processes(sid: int) -> int:
    count = 0
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                count += os.getsid(int(entry.name)) == sid
            except OSError:
                pass
    return count


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="counts the session's processes in /proc")
@pytest.mark.parametrize("processes", [3, 4, 5])  # forkserver starting, first worker, both (with the tracker)
def test_ctrl_c_at_the_start_of_an_eval_prints_no_worker_traceback(tmp_path, processes):
    """Ctrl-C reaches the whole process group, helpers and workers included, while they start."""
    cmd = [sys.executable, "-m", "cranebench.cli", "eval", "scripted", "--episodes", "40", "--workers", "2",
           "--batch", "1", "--results", str(tmp_path / "results")]
    # SIGINT at its default, as in a terminal's foreground job: a test run started in the background
    # (`pytest &`) ignores SIGINT, its children inherit that, and an eval there rightly ignores Ctrl-C.
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 60
    while time.time() < deadline and _session_processes(proc.pid) < processes:
        time.sleep(0.005)
    assert proc.poll() is None, f"the eval ended before {processes} processes were up"
    os.killpg(proc.pid, signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    assert "interrupted: every finished episode is kept" in stderr and proc.returncode == 130, stderr


def test_evaluate_from_a_script_without_a_main_guard(tmp_path):
    script = tmp_path / "unguarded.py"
    script.write_text("import cranebench\n"
                      f"frame = cranebench.evaluate('scripted', episodes=2, workers=2, batch=1, trajectories=0, "
                      f"results_dir={str(tmp_path / 'results')!r})\n"
                      "print('episodes', len(frame))\n")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert done.returncode == 0 and "episodes 2" in done.stdout, done.stderr

import csv
import importlib.util
import json
import os
import subprocess
import sys
from types import SimpleNamespace

import gymnasium as gym
import minari
import numpy as np
import pytest
import torch as th

from sb3_simplified_q import SimplifiedQ
from sb3_simplified_q.common.callbacks import EPISODE_LOG_FIELDS
from sb3_simplified_q.common.diagnostics import policy_diagnostics, sample_state_actions
from sb3_simplified_q.common.results import read_runs, write_summary, write_table
from sb3_simplified_q.data.datasets import load_robomimic_hdf5, record_episodes, write_robomimic_hdf5
from sb3_simplified_q.envs import ensure_demos

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_script(name):
    spec = importlib.util.spec_from_file_location(f"script_{name}", os.path.join(REPO, "scripts", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def fake_sweep(tmp_path_factory):
    """A sweep of 2 algorithms x 2 envs x 3 seeds: 'good' succeeds more and P-stops less than 'bad'."""
    root = tmp_path_factory.mktemp("sweep")
    rng = np.random.default_rng(0)
    rows = []
    for algo, p_success, p_stop in (("good", 0.8, 0.05), ("bad", 0.2, 0.4)):
        for env_id in ("EnvA-v0", "EnvB-v0"):
            for seed in range(3):
                run_dir = root / "runs" / algo / env_id / f"seed_{seed}"
                os.makedirs(run_dir)
                with open(run_dir / "episodes.csv", "w", newline="") as file:
                    writer = csv.DictWriter(file, fieldnames=EPISODE_LOG_FIELDS)
                    writer.writeheader()
                    for episode in range(30 + 5 * seed):  # runs of different lengths
                        success = rng.random() < p_success
                        writer.writerow(
                            {
                                "episode": episode,
                                "timesteps": 60 * (episode + 1),
                                "success": success,
                                "p_stop": (not success) and rng.random() < p_stop,
                                "return": 10.0 * success,
                                "length": 60,
                                "time": episode,
                            }
                        )
                row = {
                    "algo": algo,
                    "env_id": env_id,
                    "seed": seed,
                    "success_rate": float(np.clip(p_success + rng.normal(0, 0.05), 0, 1)),
                    "p_stop_rate": float(np.clip(p_stop + rng.normal(0, 0.03), 0, 1)),
                    "episodes": "episodes.csv",
                    "status": "ok",
                }
                write_summary(str(run_dir), row)
                rows.append({**row, "run_dir": str(run_dir)})
    write_table(rows, str(root))
    return root


def test_results_table_round_trip(fake_sweep):
    from_json = read_runs([str(fake_sweep)])
    from_csv = read_runs([str(fake_sweep / "results.csv")])
    from_dirs = read_runs([str(fake_sweep / "runs" / "good" / "EnvA-v0" / "seed_0")])
    assert len(from_json) == len(from_csv) == 12 and len(from_dirs) == 1
    assert from_csv[0]["seed"] == 0 and isinstance(from_csv[0]["success_rate"], float)
    assert from_csv[0]["episodes"] == os.path.join(from_csv[0]["run_dir"], "episodes.csv")
    assert from_dirs[0] == from_json[0]


def test_evaluate_aggregates_over_seeds(fake_sweep, tmp_path, capsys):
    out = tmp_path / "eval.json"
    report = load_script("evaluate").main(["--runs", str(fake_sweep), "--reps", "300", "--out", str(out)])
    assert json.loads(out.read_text())["envs"] == ["EnvA-v0", "EnvB-v0"]
    good, bad = report["success_rate"]["good"], report["success_rate"]["bad"]
    assert good["n_runs"] == 3 and good["n_tasks"] == 2
    assert good["iqm_ci"][0] <= good["iqm"] <= good["iqm_ci"][1] and bad["iqm"] < good["iqm_ci"][0]
    improvement = report["probability_of_improvement"]
    assert improvement["success_rate"]["good > bad"]["probability"] == 1.0
    assert improvement["p_stop_rate"]["good > bad"]["probability"] == 1.0  # good P-stops less
    assert improvement["success_rate"]["bad > good"]["probability"] == 0.0
    table = capsys.readouterr().out
    assert "| good | 3 |" in table and "| good > bad | 1.000" in table


def test_evaluate_one_model_and_plot_diagnostics(tmp_path):
    env = gym.make("Pendulum-v1", max_episode_steps=20)
    demos, _ = record_episodes(env, lambda obs: np.array([0.5], dtype=np.float32), 2, only_success=False)
    model = SimplifiedQ("MlpPolicy", env, demos=demos, batch_size=16, gradient_steps=2, policy_kwargs=dict(net_arch=[16]))
    model.learn_offline(5)
    model.save(tmp_path / "offline.zip")
    model.learn(40)
    model.save(tmp_path / "online.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")

    results = load_script("evaluate").main(
        ["--algo", "simplified_q", "--model", str(tmp_path / "online.zip"), "--env", "Pendulum-v1", "--n", "2"]
    )
    assert results["n_episodes"] == 2 and results["success_rate"] == 0.0
    # --diagnostics: the policy diagnostics on a demo file's pairs, those of policy_diagnostics on the same pairs
    write_robomimic_hdf5(tmp_path / "demos.hdf5", demos)
    argv = ["--algo", "simplified_q", "--model", str(tmp_path / "online.zip"), "--env", "Pendulum-v1"]
    diag = load_script("evaluate").main([*argv, "--n", "0", "--diagnostics", str(tmp_path / "demos.hdf5")])["diagnostics"]
    assert "n_episodes" not in diag and len(diag["action_std"]) == 1 and diag["action_std"][0] > 0
    fresh = SimplifiedQ.load(tmp_path / "online.zip", env=env, device="cpu")
    fresh.replay_buffer.add_demos(load_robomimic_hdf5(tmp_path / "demos.hdf5"))
    expected = policy_diagnostics(fresh, *sample_state_actions(fresh.replay_buffer, n=1000, seed=0, offline=True))
    for key in ("action_error", "action_std", "grad_magnitude"):
        np.testing.assert_allclose(diag[key], expected[key], rtol=1e-5)
    assert diag["q_data"] == pytest.approx(expected["q_data"], rel=1e-5)
    with pytest.raises(SystemExit):  # no rollouts and nothing else to do
        load_script("evaluate").main([*argv, "--n", "0"])
    selected = load_script("evaluate").main([*argv, "--n", "2", "--select-by-critic", "4"])  # CriticSelectedPolicy
    assert selected["n_episodes"] == 2 and selected["success_rate"] == 0.0

    models = [f"after offline={tmp_path / 'offline.zip'}", f"after online={tmp_path / 'online.zip'}"]
    argv = ["--models", *models, "--replay-buffer", str(tmp_path / "buffer.pkl"), "--n-pairs", "32", "--out", str(tmp_path)]
    paths = load_script("plot").main(argv)
    assert sorted(os.path.basename(path) for path in paths) == ["actions.png", "feature_dots.png", "q_values.png"]
    assert all(os.path.getsize(path) > 1000 for path in paths)


def test_plot_learning_curves(fake_sweep, tmp_path):
    paths = load_script("plot").main(["--runs", str(fake_sweep), "--out", str(tmp_path), "--reps", "200"])
    assert paths == [str(tmp_path / "learning_curves.png")] and os.path.getsize(paths[0]) > 1000
    with pytest.raises(SystemExit):
        load_script("plot").main([])


SWEEP_SET = [
    "n_timesteps=60",
    "offline_gradient_steps=5",
    "batch_size=16",
    "gradient_steps=2",
    "policy_kwargs='dict(net_arch=[16])'",  # no shell here: the zoo gets the Python literal as it is
    "n_demos=2",
]


@pytest.fixture(scope="module")
def sweep_demos(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("sweep_demos") / "state_2.hdf5")
    return ensure_demos(path, "VacuumGraspState-v0", n=2, verbose=0)


def sweep_args(out, demos, *extra):
    grid = ["--algos", "simplified_q", "--envs", "VacuumGraspState-v0", "--cpu-scale", "--eval-episodes", "1"]
    return [*grid, "--out", str(out), "--set", *SWEEP_SET, f"demos='{demos}'", *extra]


def run_sweep(*argv):
    """Run scripts/sweep.py as a user does (its workers import its task function from the script)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    command = [sys.executable, os.path.join(REPO, "scripts", "sweep.py"), *argv]
    result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, env=env)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    out = argv[argv.index("--out") + 1]
    with open(os.path.join(out, "results.json")) as file:
        return json.load(file)


def test_sweep_local(tmp_path, sweep_demos):
    out = tmp_path / "sweep"
    rows = run_sweep(*sweep_args(out, sweep_demos, "--grid", "ntk_coef=0.1,0.3", "--workers", "2"))
    assert [row["status"] for row in rows] == ["ok", "ok"]
    assert [row["overrides"]["ntk_coef"] for row in rows] == ["0.1", "0.3"]
    runs = read_runs([str(out)])
    assert all(os.path.isfile(run["model"]) and os.path.isfile(run["episodes"]) for run in runs)
    assert SimplifiedQ.load(runs[1]["model"]).ntk_coef == 0.3
    # Started again, the sweep reuses the finished runs
    again = run_sweep(*sweep_args(out, sweep_demos, "--grid", "ntk_coef=0.1,0.3"))
    assert [row["wall_time_s"] for row in again] == [row["wall_time_s"] for row in rows]
    report = load_script("evaluate").main(["--runs", str(out), "--reps", "100"])
    assert report["success_rate"]["simplified_q"]["n_runs"] == 2


def test_sweep_on_a_local_ray_cluster(tmp_path, sweep_demos):
    pytest.importorskip("ray")
    rows = run_sweep(*sweep_args(tmp_path / "sweep", sweep_demos, "--ray-address", "local", "--workers", "1"))
    assert len(rows) == 1 and rows[0]["status"] == "ok"
    assert os.path.isfile(tmp_path / "sweep" / "results.csv")


def test_main_job_and_resume(tmp_path, minari_store):
    main_job = load_script("main_job")
    out = tmp_path / "main"
    demos = str(tmp_path / "state_2.hdf5")
    argv = ["--out", str(out), "--demos", demos, "--n-demos", "2", "--offline-steps", "4", "--eval-episodes", "1"]
    argv += ["--no-progress", "--checkpoint-freq", "30", "--threads", "1", "--eval-every", "1", "--diag-freq", "20"]
    argv += ["--obs-mode", "state"]
    summary = main_job.main([*argv, "--episodes", "1", "--record-episodes"])
    # the run's online attempt, with its success flag, exported to Minari and read back by minari
    online = load_robomimic_hdf5(out / "online_episodes.hdf5")
    assert online.num_episodes == 1 and online.env_args["env_name"] == "VacuumGraspState-v0"
    export = ["--demos", str(out / "online_episodes.hdf5"), "--to", "minari", "--dataset-id", "run-v0"]
    load_script("export_demos").main(export)
    exported = minari.load_dataset("run-v0")
    assert exported.total_episodes == 1 and exported.total_steps == len(online)
    assert bool(next(exported.iterate_episodes()).infos["is_success"][-1]) == online.episodes[0].success
    for name in (
        "model.zip",
        "model_offline.zip",
        "config.json",
        "episodes.csv",
        "learning_curve.png",
        "eval_curve.png",
        "training_diagnostics.png",
    ):
        assert os.path.isfile(out / name), name
    assert json.loads((out / "summary.json").read_text()) == summary
    assert summary["env_id"] == "VacuumGraspState-v0" and summary["env_kwargs"] == {"obs_mode": "state"}
    config = json.loads((out / "config.json").read_text())
    assert config["env_id"] == summary["env_id"] and config["algo"] == "simplified_q" and config["actor_bc_coef"] > 0
    assert 0.0 <= summary["success_rate"] <= 1.0 and summary["offline_gradient_steps"] == 4
    # exactly one attempt, evaluated after the offline phase and at the end
    assert summary["online_episodes"] == 1 and [e["episodes"] for e in summary["evaluations"]] == [0, 1]
    assert summary["wall_time_s"] > 0

    # zero-shot: the state policy cannot read three items' state (skipped), it runs on another colour
    zero_shot = load_script("zero_shot").main(
        [
            "--runs",
            str(out),
            "--name",
            "st",
            "--n",
            "1",
            "--out",
            str(tmp_path / "zs.jsonl"),
            "--variants",
            "n_items=3",
            "item_color=blue",
        ]
    )
    assert [record["name"] for record in zero_shot] == ["st@item_color=blue"]

    resumed = main_job.main([*argv, "--episodes", "2", "--resume"])
    assert resumed["offline_gradient_steps"] == 4  # not run again
    assert resumed["online_episodes"] == 2 and resumed["gradient_steps"] > summary["gradient_steps"]
    assert [e["episodes"] for e in resumed["evaluations"]] == [2]  # its own process's evaluation only


def test_main_job_image_mode_runs_the_frozen_encoder_on_cached_latents(tmp_path):
    """The default mode: wrist images through a frozen encoder (here a small one made for the test), latents cached,
    the paper's online learning rate; config.json and summary.json say which mode and precision ran."""
    from sb3_simplified_q.common.extractors import ImageEncoder, save_encoder, write_manifest
    from sb3_simplified_q.data.latent_cache import LatentCacheReplayBuffer

    encoder = tmp_path / "encoder.pt"
    save_encoder(encoder, ImageEncoder((3, 64, 64), channels=(4,), hidden_dim=8, latent_dim=4))
    write_manifest(encoder, command="(a test's encoder)")
    main_job = load_script("main_job")
    out = tmp_path / "main"
    argv = ["--out", str(out), "--demos", str(tmp_path / "image_2.hdf5"), "--n-demos", "2", "--offline-steps", "4"]
    argv += ["--eval-episodes", "1", "--no-progress", "--threads", "1", "--eval-every", "0", "--episodes", "1"]
    records = tmp_path / "records.jsonl"
    summary = main_job.main(
        [
            *argv,
            "--diag-freq",
            "20",
            "--encoder",
            str(encoder),
            "--records",
            str(records),
            "--kwargs",
            '{"cql_mode": "margin"}',
        ]
    )
    rows = [json.loads(line) for line in records.read_text().splitlines()]
    assert [(row["name"], row["phase"], row["attempts"]) for row in rows] == [
        ("main-image", "offline", 0),
        ("main-image", "online", 1),
    ]
    assert rows[-1]["success"] == summary["success_rate"] and rows[-1]["mixed_precision"] == "float32"
    config = json.loads((out / "config.json").read_text())
    assert summary["env_id"] == config["env_id"] == "VacuumGrasp-v0" and summary["obs_mode"] == "image"
    assert config["online_learning_rate"] == 5e-5 and config["replay_buffer_class"] == "LatentCacheReplayBuffer"
    assert config["return_floor"] is True and "return_floor" in config["auto_settings"]
    assert config["cql_mode"] == "margin" and SimplifiedQ.load(out / "model.zip").cql_mode == "margin"
    assert config["mixed_precision"] == summary["mixed_precision"] == {"setting": "auto", "used": "float32"}
    model = SimplifiedQ.load(out / "model.zip")
    assert model.policy.actor.features_extractor.encoder_mode == "frozen"
    assert isinstance(model.replay_buffer, LatentCacheReplayBuffer) or model.replay_buffer is None
    assert summary["online_episodes"] == 1 and summary["offline_gradient_steps"] == 4
    # zero-shot: the image policy runs on every variant (its observations keep their shapes), records for study_report
    zero_shot = tmp_path / "zero_shot.jsonl"
    variants = ["train", "n_items=3", "item_type=can"]
    records = load_script("zero_shot").main(
        ["--runs", str(out), "--name", "img", "--n", "1", "--out", str(zero_shot), "--variants", *variants]
    )
    assert [record["name"] for record in records] == ["img@train", "img@n_items=3", "img@item_type=can"]
    assert records[1]["env_kwargs"] == {"obs_mode": "image", "n_items": 3} and records[1]["phase"] == "zero-shot"
    assert len(zero_shot.read_text().splitlines()) == 3


def test_main_job_async_learning(tmp_path):
    main_job = load_script("main_job")
    out = tmp_path / "main"
    argv = ["--out", str(out), "--demos", str(tmp_path / "state_2.hdf5"), "--n-demos", "2", "--offline-steps", "4"]
    argv += ["--eval-episodes", "1", "--no-progress", "--threads", "1", "--eval-every", "0", "--episodes", "2"]
    argv += ["--diag-freq", "20", "--obs-mode", "state"]
    summary = main_job.main([*argv, "--async-learning"])
    config = json.loads((out / "config.json").read_text())
    assert config["async_learning"] is True and config["async_max_lag"] == 60
    # the learner did one update per env step, as the serial schedule (and 4 offline ones before)
    assert summary["online_episodes"] == 2 and summary["gradient_steps"] == 4 + summary["online_timesteps"]
    assert SimplifiedQ.load(out / "model.zip").async_learning


def test_study_resumes_from_its_checkpoint_and_reports_best_and_last(tmp_path, sweep_demos, capsys):
    """A study run started again with the same --checkpoint continues after its last evaluation (records not repeated)."""
    study, report = load_script("study"), load_script("study_report")
    records, checkpoint = tmp_path / "records.jsonl", tmp_path / "checkpoint"
    common = ["--name", "t", "--demos", sweep_demos, "--episodes", "0", "--eval-episodes", "1", "--out", str(records)]
    common += ["--checkpoint", str(checkpoint), "--kwargs", json.dumps({"batch_size": 8})]
    study.main([*common, "--offline-steps", "20", "--offline-evals", "10", "20"])
    assert "resumed" not in capsys.readouterr().out
    study.main([*common, "--offline-steps", "30", "--offline-evals", "10", "20", "30"])
    assert "t seed=0 resumed from" in capsys.readouterr().out
    lines = [json.loads(line) for line in records.read_text().splitlines()]
    assert [line["offline_steps"] for line in lines] == [10, 20, 30]
    assert all(line["eval_episodes"] == 1 for line in lines)
    (state,) = [json.loads(path.read_text()) for path in checkpoint.glob("*/state.json")]  # the newest one kept
    assert state["offline_steps_done"] == 30 and state["algo"] == "simplified_q"
    report.main([str(records)])
    best = [line for line in capsys.readouterr().out.splitlines() if line.startswith("[best]")]
    assert len(best) == 1 and best[0].startswith("[best] t VacuumGraspState-v0 seeds=[0] evaluations at [10, 20, 30]")


def test_study_init_from_runs_online_from_another_runs_checkpoint(tmp_path, sweep_demos, capsys):
    """--init-from starts an offline-to-online run from a finished offline run's checkpoint: the checkpoint is evaluated
    again as the new run's offline point (the same policy on the same seeds, so the same figures), the online phase
    follows, and the source folder is never written."""
    study = load_script("study")
    source, offline_records, o2o_records = tmp_path / "offline_ckpt", tmp_path / "offline.jsonl", tmp_path / "o2o.jsonl"
    common = ["--demos", sweep_demos, "--eval-episodes", "2", "--offline-steps", "20"]
    study.main(["--name", "off", *common, "--episodes", "0", "--out", str(offline_records), "--checkpoint", str(source)])
    snapshot = {path: path.stat().st_mtime_ns for path in source.rglob("*")}
    capsys.readouterr()
    online = ["--episodes", "2", "--eval-every", "1", "--out", str(o2o_records), "--init-from", str(source)]
    settings = {"online_learning_rate": 5e-5, "gradient_steps": -1}  # the online phase's settings may change
    final = tmp_path / "final.zip"
    study.main(["--name", "o2o", *common, *online, "--kwargs", json.dumps(settings), "--save-model", str(final)])
    saved = study.ALGOS["simplified_q"].load(final, device="cpu")  # the model after its online phase
    assert saved._offline_steps_done == 20 and saved.num_timesteps > 0 and saved.online_learning_rate == 5e-5
    assert not list(tmp_path.glob(".model.*"))  # (save_model_atomic's temporary file)
    assert "o2o seed=0 started from" in capsys.readouterr().out
    (offline,) = [json.loads(line) for line in offline_records.read_text().splitlines()]
    lines = [json.loads(line) for line in o2o_records.read_text().splitlines()]
    assert (lines[0]["phase"], lines[0]["offline_steps"]) == ("offline", 20)
    assert lines[0]["success"] == offline["success"] and lines[0]["mean_return"] == offline["mean_return"]
    assert lines[0]["init_from"] == str(source)
    assert {line["phase"] for line in lines[1:]} == {"online"} and lines[-1]["attempts"] == 2
    assert {path: path.stat().st_mtime_ns for path in source.rglob("*")} == snapshot
    assert json.loads(lines[-1]["kwargs"]) == settings
    model = study.resume_from(str(source), env=gym.make("VacuumGraspState-v0"))
    assert model.online_learning_rate == 3e-4  # the study's base setting, given to the offline run's constructor
    study.set_online_settings(model, settings)
    model.learn(60)  # the settings hold in the online phase (learn() once put the constructor's back)
    rates = [group["lr"] for opt in (model.actor.optimizer, model.critic.optimizer) for group in opt.param_groups]
    assert model.gradient_steps == -1 and rates == pytest.approx([5e-5] * len(rates))
    assert model.policy.ema_actor is None
    study.set_online_settings(model, {"actor_ema_tau": 0.01, "actor_bc_coef": 2.5})  # the average: the checkpoint's actor
    assert model.actor_bc_coef == 2.5
    assert model.replay_buffer.self_imitation
    study.set_online_settings(model, {"self_imitation": False})  # the paper's "w/o SIL" for the online phase
    assert not model.replay_buffer.self_imitation and model.replay_buffer_kwargs["self_imitation"] is False
    with pytest.raises(ValueError, match="no setting 'actor_bc_coef'"):
        bc = study.ALGOS["bc"]("MultiInputPolicy", gym.make("VacuumGraspState-v0"), demos=sweep_demos)
        study.set_online_settings(bc, {"actor_bc_coef": 1.0})
    assert model.actor_ema_tau == 0.01 and th.equal(
        th.cat([p.flatten() for p in model.policy.ema_actor.parameters()]),
        th.cat([p.detach().flatten() for p in model.policy.actor.parameters()]),
    )
    study.set_online_settings(model, {"ent_coef": 1e-4})  # the entropy coefficient the online losses use
    model.learn(2)
    assert model.ent_coef == 1e-4 and float(model.ent_coef_tensor) == pytest.approx(1e-4)
    with pytest.raises(SystemExit):  # the checkpoint's own settings run: --kwargs cannot change the others
        study.parse_args(["--name", "x", "--init-from", str(source), "--kwargs", json.dumps({"batch_size": 8})])
    with pytest.raises(SystemExit):
        study.parse_args(["--name", "x", "--init-from", str(source), "--checkpoint", str(tmp_path / "other")])


def test_study_eval_stochastic_records_the_sampled_actions_without_changing_the_run(tmp_path, sweep_demos, capsys):
    """--eval-stochastic adds the sampled actions' success at every evaluation; torch's random state is put back after
    each, so the run (its offline and online updates, its deterministic evaluations) is the one without it."""
    study, report = load_script("study"), load_script("study_report")
    common = ["--name", "t", "--demos", sweep_demos, "--eval-episodes", "2", "--offline-steps", "10"]
    common += ["--episodes", "2", "--eval-every", "1", "--kwargs", json.dumps({"batch_size": 8})]
    plain, sampled = tmp_path / "plain.jsonl", tmp_path / "sampled.jsonl"
    study.main([*common, "--out", str(plain)])
    study.main([*common, "--out", str(sampled), "--eval-stochastic"])
    without = [json.loads(line) for line in plain.read_text().splitlines()]
    with_it = [json.loads(line) for line in sampled.read_text().splitlines()]
    assert len(with_it) == len(without) == 3
    for a, b in zip(without, with_it):
        assert "success_stochastic" not in a and 0.0 <= b["success_stochastic"] <= 1.0 and "p_stop_stochastic" in b
        for key in ("success", "mean_return", "train_success", "q_data", "q_pi", "action_error"):
            assert a[key] == b[key], key
    assert "success_stochastic=" in capsys.readouterr().out
    report.main([str(sampled)])
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("[report]")]
    assert len(lines) == 3 and all(" stochastic mean " in line for line in lines)
    report.main([str(plain)])
    assert " stochastic mean " not in capsys.readouterr().out


def test_study_records_mh_demos_at_their_own_default_path(tmp_path, sweep_demos, monkeypatch):
    """--demo-quality mh asks the MH demonstrator for demos/<env>_mh_50.hdf5, so PH and MH demos never mix; --n-demos
    names its own file, so a larger demo set never reuses the 50-demo one."""
    study = load_script("study")
    asked = []

    def fake_ensure_demos(path, env_id, env_kwargs, n, seed, quality, verbose):
        asked.append((path, env_id, n, seed, quality))
        return sweep_demos

    monkeypatch.setattr(study, "ensure_demos", fake_ensure_demos)
    common = ["--name", "t", "--episodes", "0", "--eval-episodes", "1", "--offline-steps", "2", "--offline-evals", "2"]
    common += ["--kwargs", json.dumps({"batch_size": 8}), "--out", str(tmp_path / "records.jsonl")]
    study.main([*common, "--demo-quality", "mh"])
    study.main(common)
    study.main([*common, "--n-demos", "200"])
    assert asked == [
        ("demos/VacuumGraspState-v0_mh_50.hdf5", "VacuumGraspState-v0", 50, 0, "mh"),
        ("demos/VacuumGraspState-v0_50.hdf5", "VacuumGraspState-v0", 50, 0, "ph"),
        ("demos/VacuumGraspState-v0_200.hdf5", "VacuumGraspState-v0", 200, 0, "ph"),
    ]


def test_robomimic_study_commands_and_finished_runs(tmp_path):
    driver = load_script("robomimic_study")
    records = tmp_path / "records.jsonl"
    args = SimpleNamespace(
        steps=20_000, eval_every=10_000, eval_episodes=50, records=str(records), checkpoints="ck", quality="ph"
    )
    cmd = driver.command("sq", "RobomimicLift-v0", 2, args)
    assert cmd[cmd.index("--name") + 1] == "rm-sq-20k" and cmd[cmd.index("--algo") + 1] == "simplified_q"
    assert cmd[cmd.index("--demo-quality") + 1] == "ph"
    assert cmd[cmd.index("--offline-evals") + 1 : cmd.index("--episodes")] == ["10000", "20000"]
    assert json.loads(cmd[cmd.index("--kwargs") + 1])["cql_mode"] == "margin"
    assert cmd[cmd.index("--checkpoint") + 1] == os.path.join("ck", "sq-RobomimicLift-v0-2")
    assert not driver.finished(str(records), "rm-sq-20k", "RobomimicLift-v0", 2, 20_000)
    record = {"name": "rm-sq-20k", "env": "RobomimicLift-v0", "seed": 2, "phase": "offline", "offline_steps": 10_000}
    records.write_text(json.dumps(record) + "\n")
    assert not driver.finished(str(records), "rm-sq-20k", "RobomimicLift-v0", 2, 20_000)  # stopped half-way
    records.write_text(records.read_text() + json.dumps({**record, "offline_steps": 20_000}) + "\n")
    assert driver.finished(str(records), "rm-sq-20k", "RobomimicLift-v0", 2, 20_000)
    # the MH demos: their own names, checkpoints and demo quality, so PH records never count for them
    mh = driver.command("sq", "RobomimicLift-v0", 2, SimpleNamespace(**{**vars(args), "quality": "mh"}))
    assert mh[mh.index("--name") + 1] == "rm-sq-mh-20k" and mh[mh.index("--demo-quality") + 1] == "mh"
    assert mh[mh.index("--checkpoint") + 1] == os.path.join("ck", "sq-mh-RobomimicLift-v0-2")
    assert json.loads(mh[mh.index("--env-kwargs") + 1]) == {"horizon": "mh"} and "--env-kwargs" not in cmd
    assert not driver.finished(str(records), "rm-sq-mh-20k", "RobomimicLift-v0", 2, 20_000)
    # the Monte Carlo floor: the same settings and return_floor, its own name and checkpoints
    floor = driver.command("sq-floor", "RobomimicCan-v0", 0, args)
    assert floor[floor.index("--name") + 1] == "rm-sq-floor-20k"
    assert json.loads(floor[floor.index("--kwargs") + 1]) == {**driver.CONFIGS["sq"][1], "return_floor": True}
    assert floor[floor.index("--checkpoint") + 1] == os.path.join("ck", "sq-floor-RobomimicCan-v0-0")


def test_main_job_e2e_encoder_trains_one_encoder_each_without_the_latent_cache():
    """``--encoder e2e``: the paper's end-to-end agent at the CPU's width (no checkpoint, no cache, online lr 3e-4)."""
    main_job = load_script("main_job")
    kwargs = main_job.hyperparameters("image", encoder="e2e")
    extractor = kwargs["policy_kwargs"]["features_extractor_kwargs"]
    assert extractor == {"encoder_mode": "e2e", "channels": main_job.E2E_CHANNELS}
    assert kwargs["policy_kwargs"]["share_features_extractor"] is False
    assert kwargs["replay_buffer_class"] is None and kwargs["online_learning_rate"] == 3e-4
    frozen = main_job.hyperparameters("image")
    assert frozen["policy_kwargs"]["features_extractor_kwargs"]["encoder_mode"] == "frozen"
    assert "online_learning_rate" not in frozen  # the class's "auto": 5e-5 with demos
    model = SimplifiedQ("MultiInputPolicy", gym.make("VacuumGrasp-v0", obs_mode="image"), device="cpu", **kwargs)
    actor_encoder = model.policy.actor.features_extractor
    assert actor_encoder.encoder_mode == "e2e" and actor_encoder is not model.policy.critic.features_extractor
    assert any(p.requires_grad for p in actor_encoder.parameters())


def test_study_build_model_resolves_class_names_in_the_json(sweep_demos):
    """--kwargs is JSON: activation and optimizer classes are given by name (th.nn's, th.optim's)."""
    study = load_script("study")
    env = gym.make("VacuumGraspState-v0")
    policy_kwargs = {"activation_fn": "ReLU", "optimizer_class": "AdamW", "optimizer_kwargs": {"weight_decay": 0.1}}
    args = study.parse_args(["--name", "t", "--algo", "bc", "--kwargs", json.dumps({"policy_kwargs": policy_kwargs})])
    model = study.build_model(args, env, sweep_demos)
    optimizer = model.policy.actor.optimizer
    assert isinstance(optimizer, th.optim.AdamW) and optimizer.param_groups[0]["weight_decay"] == 0.1
    assert any(isinstance(layer, th.nn.ReLU) for layer in model.policy.actor.latent_pi)


def test_study_passes_every_kwargs_entry_to_bc(sweep_demos):
    """BC gets each --kwargs entry (the base settings only where it takes them): a BC option reaches the model, and one
    BC does not take is an error rather than a silently different run."""
    study = load_script("study")
    env = gym.make("VacuumGraspState-v0")
    args = study.parse_args(["--name", "t", "--algo", "bc", "--kwargs", json.dumps({"actor_ema_tau": 0.01})])
    model = study.build_model(args, env, sweep_demos)
    assert model.actor_ema_tau == 0.01 and model.policy.ema_actor is not None
    args = study.parse_args(["--name", "t", "--algo", "bc", "--kwargs", json.dumps({"cql_alpha": 1.0})])
    with pytest.raises(TypeError, match="cql_alpha"):
        study.build_model(args, env, sweep_demos)

"""
The main job (``make run``): Simplified Q, offline then online, on the vacuum-grasping env at CPU scale. By default
it runs the paper's image agent: the wrist camera's 64x64 image with the proprioception and the vacuum reading
(``VacuumGrasp-v0``), encoded by the shipped frozen HILP encoder (``shipped:hilp_vacuum_grasp``, ``make encoder``)
whose latents are cached in the replay buffer, with the paper's online learning rate for a frozen encoder (5e-5).
``--obs-mode state`` runs the privileged-state mode (``VacuumGraspState-v0``), which only a simulator has.

1. records 50 scripted demos into ``demos/<env id>_50.hdf5`` unless the file is there;
2. trains Simplified Q offline on them, then online for a number of attempts, with a progress bar and atomic
   checkpoints (``--resume`` continues an interrupted run from the newest one);
3. evaluates the final policy over 50 attempts (deterministic actions, seeds unseen in training);
4. writes a results folder: ``model.zip`` (and ``model_offline.zip``), ``config.json``, ``episodes.csv``,
   ``progress.csv``, ``learning_curve.png``, the diagnostic figures and ``summary.json`` (success and P-stop
   rates, wall times).

The algorithm's settings are the class's ``"auto"`` ones with demonstrations (``docs/robomimic.md``: the same on
robomimic Lift and on this env) at the learning study's CPU widths (``docs/results.md``); ``--kwargs`` changes any of
them. ``summary.json`` and ``config.json`` record the mode, the env id, its keyword arguments, the algorithm, the
values the settings took and the precision that ran, so
``python scripts/evaluate.py --algo simplified_q --model <out>/model.zip --env <env id> --n 50`` re-evaluates it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from torch import nn

import sb3_simplified_q
from sb3_simplified_q import SimplifiedQ
from sb3_simplified_q.common.callbacks import (
    AtomicCheckpointCallback,
    CriticDiagnosticsCallback,
    EpisodeLogCallback,
    HeldOutEvalCallback,
    ProgressBarCallback,
    read_episode_log,
    resume_from,
)
from sb3_simplified_q.common.diagnostics import sample_state_actions
from sb3_simplified_q.common.extractors import image_policy_kwargs
from sb3_simplified_q.common.performance import keep_freed_memory
from sb3_simplified_q.common.plotting import (
    diagnostic_figures,
    learning_curves_from_logs,
    plot_evaluations,
    plot_training_diagnostics,
)
from sb3_simplified_q.common.results import append_record, evaluation_record
from sb3_simplified_q.data.datasets import RecordEpisodes, write_robomimic_hdf5
from sb3_simplified_q.data.latent_cache import LatentCacheReplayBuffer
from sb3_simplified_q.data.sources import source_format
from sb3_simplified_q.envs import ensure_demos
from sb3_simplified_q.simplified_q.simplified_q import AUTO_WITH_DEMOS

#: The online attempts of a run recorded with --record-episodes
ONLINE_EPISODES = "online_episodes.hdf5"
EPISODE_STEPS = 60
#: The grasping env's action dimensions (linear and angular tool velocity, vacuum)
DIMS = ["vx", "vy", "vz", "wx", "wy", "wz", "vacuum"]
#: Evaluation attempt k is reset with EVAL_SEED + k: seeds the training attempts do not use
EVAL_SEED = 1_000_000
#: Observation mode -> registered env id and its keyword arguments
ENVS: dict[str, tuple[str, dict[str, Any]]] = {
    "state": ("VacuumGraspState-v0", {"obs_mode": "state"}),
    "image": ("VacuumGrasp-v0", {"obs_mode": "image"}),
}
#: The image agent's encoder: the shipped HILP encoder (sb3_simplified_q/encoders/)
DEFAULT_ENCODER = "shipped:hilp_vacuum_grasp"
#: ``--encoder e2e``: the paper's end-to-end agent instead, one encoder each for actor and critic (the shipped
#: encoder's architecture at half its channels, trained from scratch by their losses), no latent cache, and the paper's
#: online learning rate for it (3e-4, its offline rate). Half the channels: one E2E update at the shipped width costs
#: about 65 times the frozen one on one CPU thread (docs/results.md)
E2E = "e2e"
E2E_CHANNELS = (8, 16, 32)
E2E_HYPERPARAMS: dict[str, Any] = {"replay_buffer_class": None, "online_learning_rate": 3e-4}
#: CPU-scale hyperparameters of Simplified Q shared by both modes (the paper's are in zoo_configs/simplified_q.yml).
#: The rest are the class's "auto" settings with demonstrations (``AUTO_WITH_DEMOS``): CQL 1.0 in its margin form, NTK
#: beta 0.2, 3-step returns, a BC term in the actor (1.0, scaled by the critic's action slope), a fixed entropy
#: coefficient 0.01, the online learning rate 5e-5 and the TD targets raised to the Monte Carlo returns to go
#: (``return_floor``; docs/robomimic.md, docs/results.md); config.json records them
CPU_HYPERPARAMS: dict[str, Any] = {
    "learning_rate": 3e-4,  # the offline phase's ("auto" online: 5e-5)
    "batch_size": 256,  # 128 demo + 128 online transitions online
    "buffer_size": 100_000,
    "train_freq": (1, "episode"),
    "gradient_steps": 60,  # the paper's 60 updates after every attempt
    "gamma": 0.99,
    "stats_window_size": 10,
    "policy_kwargs": {
        "net_arch": {"pi": [64, 64], "qf": [256, 256]},
        "activation_fn": nn.Tanh,
        "critic_activation_fn": nn.ReLU,
    },
}
#: Per-mode changes: the image agent's frozen encoder and its latent cache
MODE_HYPERPARAMS: dict[str, dict[str, Any]] = {"state": {}, "image": {"replay_buffer_class": LatentCacheReplayBuffer}}
#: Per-mode defaults of the phases (offline gradient steps, online attempts). The image agent keeps improving past
#: 200 attempts (69% / 9% P-stop at 200, 71% / 4% at 400, 79% / 3% at 600 over 3 seeds, docs/results.md); 400 is the
#: most that keeps the whole ``make run`` within 20 minutes on a 2-core CPU with native bf16
MODE_PHASES: dict[str, tuple[int, int]] = {"state": (5000, 200), "image": (5000, 400)}


#: With --async-learning: one update per env step at most, each attempt at most one attempt behind that schedule
ASYNC_HYPERPARAMS: dict[str, Any] = {"async_learning": True, "async_utd": 1.0, "async_max_lag": 60}


def hyperparameters(
    obs_mode: str, async_learning: bool = False, encoder: str = DEFAULT_ENCODER, overrides: dict[str, Any] | None = None
) -> dict[str, Any]:
    """
    The algorithm's keyword arguments of an observation mode (serial, or asynchronous acting and learning).

    :param obs_mode: ``"state"`` or ``"image"``
    :param async_learning: Whether acting and learning run at the same time
    :param encoder: The image mode's frozen encoder (a checkpoint, or ``"shipped:<name>"``), or ``"e2e"``: an encoder
        trained end to end
    :param overrides: Settings over those (``--kwargs``; not ``policy_kwargs``)
    """
    if overrides and "policy_kwargs" in overrides:
        raise ValueError("--kwargs sets the algorithm's settings; the networks are the mode's (policy_kwargs is not taken)")
    e2e = obs_mode == "image" and encoder == E2E
    kwargs = {**CPU_HYPERPARAMS, **MODE_HYPERPARAMS[obs_mode], **(ASYNC_HYPERPARAMS if async_learning else {})}
    kwargs.update({**(E2E_HYPERPARAMS if e2e else {}), **(overrides or {})})
    if obs_mode == "image":  # the study's MLP widths on the encoder's latent
        arch = CPU_HYPERPARAMS["policy_kwargs"]["net_arch"]
        mode, checkpoint, extra = ("e2e", None, {"channels": E2E_CHANNELS}) if e2e else ("frozen", encoder, {})
        image = image_policy_kwargs(mode, checkpoint, actor_arch=tuple(arch["pi"]), critic_arch=tuple(arch["qf"]), **extra)
        kwargs["policy_kwargs"] = {**kwargs["policy_kwargs"], **image}
    return kwargs


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/main_job", help="Results folder")
    parser.add_argument("--obs-mode", default="image", choices=sorted(ENVS), help="Wrist images or privileged state")
    parser.add_argument(
        "--encoder",
        default=DEFAULT_ENCODER,
        help=f"Image mode: the frozen encoder (a checkpoint, or shipped:<name>), or {E2E!r}: one trained end to end",
    )
    parser.add_argument(
        "--demos",
        default=None,
        help="Demo file, recorded when missing (default demos/<env id>_50.hdf5), or a Minari source "
        "(minari:<dataset id>, a dataset folder)",
    )
    parser.add_argument(
        "--record-episodes",
        action="store_true",
        help=f"Write the online attempts (success flags included) to <out>/{ONLINE_EPISODES} (robomimic HDF5)",
    )
    parser.add_argument("--n-demos", type=int, default=50, help="Number of demos to record when the file is missing")
    parser.add_argument("--offline-steps", type=int, default=None, help="Offline gradient steps (5000)")
    parser.add_argument(
        "--episodes", type=int, default=None, help="Online attempts of 60 steps at most (image 400, state 200)"
    )
    parser.add_argument("--eval-episodes", type=int, default=50, help="Attempts of each held-out evaluation")
    parser.add_argument("--eval-every", type=int, default=100, help="Online attempts between two evaluations (0: none)")
    parser.add_argument("--seed", type=int, default=0, help="Seed of the run")
    parser.add_argument("--diag-freq", type=int, default=250, help="Training steps between two diag/ measurements")
    parser.add_argument("--checkpoint-freq", type=int, default=600, help="Training steps between two checkpoints")
    parser.add_argument(
        "--async-learning", action="store_true", help="Act and learn at the same time (docs/async.md; offline stays serial)"
    )
    parser.add_argument(
        "--kwargs",
        default="{}",
        help='JSON of algorithm settings over the mode\'s (e.g. \'{"cql_mode": "margin", "actor_bc_scale": "grad"}\')',
    )
    parser.add_argument(
        "--records",
        default=None,
        help="Also append each held-out evaluation to this JSONL file, as scripts/study.py does (study_report.py reads it)",
    )
    parser.add_argument("--name", default=None, help="The run's name in --records (default main-<obs mode>)")
    parser.add_argument("--resume", action="store_true", help="Continue from the newest checkpoint in --out")
    parser.add_argument("--threads", type=int, default=1, help="PyTorch threads (1 is fastest on a shared machine)")
    parser.add_argument("--no-progress", action="store_true", help="Hide the progress bar")
    args = parser.parse_args(argv)
    args.env_id = ENVS[args.obs_mode][0]
    default_offline, default_episodes = MODE_PHASES[args.obs_mode]
    args.offline_steps = default_offline if args.offline_steps is None else args.offline_steps
    args.episodes = default_episodes if args.episodes is None else args.episodes
    args.demos = args.demos or f"demos/{args.env_id}_50.hdf5"
    return args


def make_env(obs_mode: str, seed: int | None = None) -> gym.Env:
    env_id, env_kwargs = ENVS[obs_mode]
    env = Monitor(gym.make(env_id, **env_kwargs))
    if seed is not None:
        env.reset(seed=seed)
    return env


def train(
    args: argparse.Namespace, out: str, algo_kwargs: dict[str, Any]
) -> tuple[SimplifiedQ, dict[str, float], list[dict[str, Any]]]:
    """
    Offline then online training; the model after the offline phase is saved as ``model_offline.zip``. Held-out
    evaluations run after the offline phase, every ``--eval-every`` online attempts and at the end (the last is the
    final result); a resumed run has those of its own process only.

    :param args: The command line
    :param out: The results folder
    :param algo_kwargs: The algorithm's keyword arguments (``hyperparameters``)
    """
    checkpoints = os.path.join(out, "checkpoints")
    env = make_env(args.obs_mode, args.seed)
    if args.record_episodes:  # every online attempt, with its success flag (scripts/export_demos.py converts it)
        env = RecordEpisodes(env, env_kwargs=ENVS[args.obs_mode][1])
    if args.resume and os.path.isdir(checkpoints):
        model = resume_from(checkpoints, env=env)
        print(f"Resumed from {checkpoints}: {model._offline_steps_done} offline steps, {model.num_timesteps} env steps")
    else:
        model = SimplifiedQ(
            "MultiInputPolicy",
            env,
            demos=os.path.abspath(args.demos) if source_format(args.demos)[0] == "hdf5" else args.demos,  # any folder
            offline_gradient_steps=args.offline_steps,
            seed=args.seed,
            **algo_kwargs,
        )
    model.set_logger(configure(out, ["csv"]))
    env_id, env_kwargs = ENVS[args.obs_mode]
    eval_env = gym.make(env_id, **env_kwargs)
    on_eval = None if args.records is None else record_evaluation(args, model, time.time())
    held_out = HeldOutEvalCallback(
        eval_env, args.eval_every, args.eval_episodes, EVAL_SEED, max_episodes=args.episodes, on_eval=on_eval
    )
    callbacks = [
        held_out,
        EpisodeLogCallback(os.path.join(out, "episodes.csv")),
        CriticDiagnosticsCallback(freq=args.diag_freq, n_pairs=256),
        AtomicCheckpointCallback(args.checkpoint_freq, checkpoints),
    ]
    if not args.no_progress:
        callbacks.insert(0, ProgressBarCallback())
    times = {}
    start = time.time()
    remaining_offline = model.offline_gradient_steps - model._offline_steps_done
    if remaining_offline > 0:
        model.learn_offline(remaining_offline, callback=callbacks, log_interval=250)
    offline_path = os.path.join(out, "model_offline.zip")
    if not os.path.exists(offline_path):
        model.save(offline_path)
    times["offline_s"] = time.time() - start
    start = time.time()
    held_out.init_callback(model)
    if model._episode_num == 0:
        held_out.evaluate()  # the start of the learning curve: the policy after the offline phase
    times["offline_eval_s"] = time.time() - start
    start = time.time()
    if model._episode_num < args.episodes:
        resumed = model.num_timesteps > 0
        # at most 60 steps an attempt: the callback stops after args.episodes attempts (a P-stop shortens one)
        remaining = (args.episodes - model._episode_num) * EPISODE_STEPS
        model.learn(remaining, callback=callbacks, reset_num_timesteps=not resumed)
        model.logger.dump(step=model.num_timesteps)  # what was recorded since the last dump (the last attempts)
    times["online_s"] = time.time() - start
    model.save(os.path.join(out, "model.zip"))
    if args.record_episodes and env.dataset.num_episodes > 0:
        write_robomimic_hdf5(os.path.join(out, ONLINE_EPISODES), env.dataset)
    start = time.time()
    held_out.evaluate()
    times["eval_s"] = time.time() - start
    env.close()
    eval_env.close()
    return model, times, held_out.history


def record_evaluation(args: argparse.Namespace, model: SimplifiedQ, start: float) -> Any:
    """
    :return: The ``on_eval`` of the held-out evaluations that appends each to ``--records`` in the records' format of
        ``scripts/study.py`` (with the diagnostics on 1000 demo state-action pairs)
    """

    def on_eval(result: dict[str, Any]) -> None:
        record = evaluation_record(
            args.name or f"main-{args.obs_mode}",
            "simplified_q",
            args.env_id,
            args.seed,
            "offline" if result["episodes"] == 0 else "online",
            model._offline_steps_done,
            result,
            model,
            wall_s=round(time.time() - start, 1),
            obs_mode=args.obs_mode,
            encoder=args.encoder if args.obs_mode == "image" else None,
            mixed_precision=model.policy.mixed_precision or "float32",
        )
        append_record(args.records, record)
        print(
            f"[main] {record['name']} seed={args.seed} attempts={record['attempts']} success={record['success']:.2f} "
            f"p_stop={record['p_stop']:.2f} wall={record['wall_s']}s",
            flush=True,
        )

    return on_eval


def figures(model: SimplifiedQ, out: str, evaluations: list[dict[str, Any]]) -> list[str]:
    """
    The learning curves (training attempts per block of 10, and the held-out evaluations from the offline phase on)
    the ``diag/`` entries over training, and, on 512 stored state-action pairs, the diagnostics after the offline and
    online phases.
    """
    rows = read_episode_log(os.path.join(out, "episodes.csv"))
    block = 10 if len(rows) >= 10 else 1  # the paper's rate per 10 episodes, unless the run is shorter
    paths = [learning_curves_from_logs({"Simplified Q": [rows]}, os.path.join(out, "learning_curve.png"), block)]
    paths.append(plot_evaluations(evaluations, os.path.join(out, "eval_curve.png")))
    diagnostics_png = os.path.join(out, "training_diagnostics.png")
    paths.append(plot_training_diagnostics(os.path.join(out, "progress.csv"), diagnostics_png, DIMS))
    observations, actions = sample_state_actions(model.replay_buffer, n=512, seed=0)
    offline_model = SimplifiedQ.load(os.path.join(out, "model_offline.zip"), device=model.device)
    models = {"after offline": offline_model, "after online": model}
    return paths + diagnostic_figures(models, observations, actions, out)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    if args.threads > 0:
        th.set_num_threads(args.threads)
    keep_freed_memory()  # (a faster training step on CPU: see its docstring)
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    start = time.time()
    load_start = os.getloadavg()[0]

    demo_start = time.time()
    env_id, env_kwargs = ENVS[args.obs_mode]
    ensure_demos(args.demos, env_id, env_kwargs, n=args.n_demos, seed=0)
    demo_s = time.time() - demo_start

    algo_kwargs = hyperparameters(args.obs_mode, args.async_learning, args.encoder, json.loads(args.kwargs))
    config = {"env_id": env_id, "env_kwargs": env_kwargs, "algo": "simplified_q", **vars(args), **algo_kwargs}
    config["policy_kwargs"] = {key: getattr(value, "__name__", value) for key, value in algo_kwargs["policy_kwargs"].items()}
    config["replay_buffer_class"] = getattr(algo_kwargs.get("replay_buffer_class"), "__name__", None)

    def write_config() -> None:
        with open(os.path.join(out, "config.json"), "w") as file:
            json.dump(config, file, indent=2, default=str)

    write_config()
    model, times, evaluations = train(args, out, algo_kwargs)
    # the values the "auto" settings took (with demonstrations), and the BC term's scale
    config.update({name: getattr(model, name) for name in AUTO_WITH_DEMOS}, actor_bc_scale=model.actor_bc_scale)
    config["auto_settings"] = [name for name in AUTO_WITH_DEMOS if getattr(model, f"{name}_setting", None) == "auto"]
    # what mixed_precision="auto" picked on this machine (bf16 where the CPU runs it natively, else float32)
    precision = {"setting": model.policy_kwargs.get("mixed_precision"), "used": model.policy.mixed_precision or "float32"}
    config["mixed_precision"] = precision
    write_config()
    results = evaluations[-1]
    paths = figures(model, out, evaluations)

    rows = read_episode_log(os.path.join(out, "episodes.csv"))
    last = rows[-10:]
    summary = {
        "env_id": env_id,
        "env_kwargs": env_kwargs,
        "algo": "simplified_q",
        "obs_mode": args.obs_mode,
        "encoder": args.encoder if args.obs_mode == "image" else None,
        "mixed_precision": precision,
        "evaluate_command": f"python scripts/evaluate.py --algo simplified_q --model {os.path.join(out, 'model.zip')} "
        f"--env {env_id} --n {args.eval_episodes} --seed {EVAL_SEED}",
        "seed": args.seed,
        "success_rate": results["success_rate"],
        "p_stop_rate": results["p_stop_rate"],
        "mean_return": results["mean_return"],
        "eval_episodes": args.eval_episodes,
        "eval_seed": EVAL_SEED,
        "offline_success_rate": evaluations[0]["success_rate"] if evaluations[0]["episodes"] == 0 else None,
        "evaluations": evaluations,
        "offline_gradient_steps": int(model._offline_steps_done),
        "online_episodes": len(rows),
        "online_timesteps": int(model.num_timesteps),
        "gradient_steps": int(model._n_updates),
        "train_success_rate_last_10": float(np.mean([row["success"] for row in last])) if last else None,
        "train_p_stop_rate_last_10": float(np.mean([row["p_stop"] for row in last])) if last else None,
        "self_imitated_episodes": int(getattr(model.replay_buffer, "n_self_imitated", 0)),
        "wall_time_s": time.time() - start,
        "demo_s": demo_s,
        **times,
        "machine": {
            "cpus": os.cpu_count(),
            "torch_threads": th.get_num_threads(),
            "cpu_capability": th.backends.cpu.get_cpu_capability(),
            "load_average_start": load_start,
            "load_average_end": os.getloadavg()[0],
            "python": platform.python_version(),
            "torch": th.__version__,
            "sb3_simplified_q": sb3_simplified_q.__version__,
        },
    }
    summary_path = os.path.join(out, "summary.json")
    with open(summary_path, "w") as file:
        json.dump(summary, file, indent=2)
    print(
        f"\nSimplified Q ({args.obs_mode} mode, {precision['used']}) on {env_id}: success rate {summary['success_rate']:.0%}, "
        f"P-stop rate {summary['p_stop_rate']:.0%} "
        f"over {args.eval_episodes} attempts; wall time {summary['wall_time_s'] / 60:.1f} min"
    )
    print(f"Results in {out}:")
    for name in ("summary.json", "config.json", "model.zip", "model_offline.zip", "episodes.csv", "progress.csv"):
        print(f"  {os.path.join(out, name)}")
    for path in paths:
        print(f"  {path}")
    return summary


if __name__ == "__main__":
    main(sys.argv[1:])

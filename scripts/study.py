"""
Learning study on the grasping env: one run of an algorithm (offline phase, then the paper's online protocol) with
held-out evaluations along the way. Every evaluation prints one ``[study]`` line and appends a JSON record to
``--out``; ``scripts/study_report.py`` aggregates the records over seeds (IQM and 95% bootstrap CIs).

    python scripts/study.py --name sq --algo simplified_q --seed 0 --offline-steps 5000 --offline-evals 2500 5000 \\
        --episodes 200 --eval-every 50 --kwargs '{"cql_alpha": 1.0}' --out results/study/records.jsonl

Evaluation attempt ``k`` is reset with seed ``1_000_000 + k`` (never a training or demo seed); deterministic actions
(``--eval-stochastic`` also evaluates the sampled ones on the same attempts, without changing the run).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import gymnasium as gym
import torch as th
from stable_baselines3.common.logger import configure
from torch import nn

import sb3_simplified_q.envs  # noqa: F401 - registers the envs
from sb3_simplified_q import ALGOS
from sb3_simplified_q.common.callbacks import (
    AtomicCheckpointCallback,
    HeldOutEvalCallback,
    list_checkpoints,
    resume_from,
    save_model_atomic,
)
from sb3_simplified_q.common.evaluation import evaluate_policy_success
from sb3_simplified_q.common.extractors import image_policy_kwargs
from sb3_simplified_q.common.performance import keep_freed_memory
from sb3_simplified_q.common.results import append_record, evaluation_record
from sb3_simplified_q.data.latent_cache import LatentCacheReplayBuffer
from sb3_simplified_q.envs import ensure_demos

EVAL_SEED = 1_000_000
#: The CPU-scale base configuration of the study (state mode); ``--kwargs`` overrides any entry
BASE_KWARGS: dict[str, Any] = {
    "learning_rate": 3e-4,
    "online_learning_rate": 3e-4,  # (the class's "auto" with demos is 5e-5)
    "batch_size": 256,
    "buffer_size": 100_000,
    "train_freq": (1, "episode"),
    "gradient_steps": 60,
    "n_steps": 3,
    "gamma": 0.99,
    "ent_coef": "auto_0.01",
    "cql_alpha": 1.0,
    "cql_mode": "weighted",
    "actor_bc_coef": 0.0,
    "ntk_coef": 0.2,
    "return_floor": False,  # (the class's "auto" with demos is True)
    "policy_kwargs": {
        "net_arch": {"pi": [64, 64], "qf": [256, 256]},
        "activation_fn": nn.Tanh,
        "critic_activation_fn": nn.ReLU,
    },
}
#: The settings --kwargs may change on a model started with --init-from: those of its online phase
ONLINE_KEYS = ("online_learning_rate", "gradient_steps", "actor_ema_tau", "actor_bc_coef", "ent_coef", "self_imitation")
#: Keys of BASE_KWARGS that BC takes (its --kwargs entries are all passed on)
BC_KEYS = ("learning_rate", "batch_size", "buffer_size", "bc_target_clip")


def _fmt(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _mean2(values: list[float] | None) -> float | None:
    """Mean of the first two entries (the x and y speeds of the grasping env)."""
    return None if values is None else (values[0] + values[1]) / 2


def _last_dimension(record: dict[str, Any]) -> str:
    """The diagnostics of the last action dimension (the gripper or the vacuum command), for the printed line."""
    if "sign_agreement" not in record:
        return ""
    text = f" last: err={record['action_error'][-1]:.3f} sign={record['sign_agreement'][-1]:.2f}"
    if "grad_mean" in record:
        text += f" dq={record['grad_mean'][-1]:.3g}/{record['grad_magnitude'][-1]:.3g}"
    if "bc_grad_magnitude" in record:
        text += f" bc={record['bc_grad_magnitude'][-1]:.3g}"
    if "cql_weight" in record:
        text += f" cql_w={record['cql_weight']:.3g}"
    return text


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--name", required=True, help="Name of the configuration (a column of the report)")
    parser.add_argument("--algo", default="simplified_q", choices=sorted(ALGOS))
    parser.add_argument("--env", default="VacuumGraspState-v0")
    parser.add_argument("--env-kwargs", default="{}", help="JSON keyword arguments of gym.make")
    parser.add_argument(
        "--demos",
        default=None,
        help="Demo file (default demos/<env>_<n>.hdf5, or <env>_mh_<n>.hdf5, with n from --n-demos; recorded when missing)",
    )
    parser.add_argument(
        "--n-demos",
        type=int,
        default=50,
        help="Successful episodes recorded into a missing --demos file (50; robomimic's PH datasets hold 200, MH 300)",
    )
    parser.add_argument(
        "--demo-quality",
        default="ph",
        choices=["ph", "mh"],
        help="The scripted demonstrator that records a missing --demos file: proficient (ph) or mixed-skill (mh)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--offline-steps", type=int, default=5000)
    parser.add_argument("--offline-evals", type=int, nargs="*", default=None, help="Offline steps to evaluate at")
    parser.add_argument("--episodes", type=int, default=200, help="Online attempts (0: offline only)")
    parser.add_argument("--eval-every", type=int, default=50, help="Online attempts between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--kwargs", default="{}", help="JSON overrides of the algorithm's keyword arguments")
    parser.add_argument("--out", default="results/study/records.jsonl")
    parser.add_argument(
        "--encoder",
        default=None,
        help="Image agent: a pretrained encoder checkpoint (frozen, scripts/pretrain_encoder.py) or 'random'; the "
        "latents are cached (LatentCacheReplayBuffer) and the actor and critics keep the study's widths",
    )
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--demo-seed", type=int, default=0, help="Seed of the first demo attempt when --demos is recorded")
    parser.add_argument("--eval-seed", type=int, default=EVAL_SEED, help="Evaluation attempt k is reset with this + k")
    parser.add_argument(
        "--eval-stochastic",
        action="store_true",
        help="Also evaluate the sampled actions at every evaluation, on the same attempts (success_stochastic and "
        "p_stop_stochastic in the records); torch's random state is put back after, so the run itself is unchanged",
    )
    parser.add_argument(
        "--class-defaults",
        action="store_true",
        help="Build the algorithm with its own defaults (demos, seed and --kwargs only) instead of the study's settings",
    )
    parser.add_argument(
        "--checkpoint",
        default=None,
        help="Folder of an atomic checkpoint of the offline phase, written after every offline evaluation; a run "
        "started again with the same folder resumes after the last evaluation it recorded",
    )
    parser.add_argument(
        "--save-model",
        default=None,
        help="Save the model as it is at the end of the run (after its online phase) to this .zip (written atomically)",
    )
    parser.add_argument(
        "--init-from",
        default=None,
        help="Start from the newest checkpoint in another run's --checkpoint folder (read, never written): its offline "
        "steps count as this run's, and it is evaluated again as this run's first offline point (offline to online "
        "from a finished offline run)",
    )
    args = parser.parse_args(argv)
    if args.init_from is not None and args.checkpoint is not None:
        parser.error("--init-from starts a run from another run's checkpoint; --checkpoint resumes this one: give one")
    if args.init_from is not None and set(json.loads(args.kwargs)) - set(ONLINE_KEYS):
        parser.error(f"--init-from runs the checkpoint's own settings; --kwargs may set only {', '.join(ONLINE_KEYS)}")
    return args


def stochastic_evaluation(model: Any, env: gym.Env, n_episodes: int, seed: int) -> dict[str, float]:
    """
    Evaluate a model's sampled actions, leaving torch's random state (CPU and CUDA) as it was, so that the training
    that follows draws what it would have drawn without this evaluation.

    :param model: The model
    :param env: The evaluation env
    :param n_episodes: Attempts
    :param seed: Seed of the first attempt (``evaluate_policy_success``)
    :return: ``success_stochastic`` and ``p_stop_stochastic``
    """
    with th.random.fork_rng():  # (the CPU's and every visible CUDA device's states, put back on exit)
        result = evaluate_policy_success(model, env, n_episodes=n_episodes, deterministic=False, seed=seed)
    return {"success_stochastic": result["success_rate"], "p_stop_stochastic": result["p_stop_rate"]}


def set_online_settings(model: Any, settings: dict[str, Any]) -> None:
    """
    Change the online phase's settings of a loaded model (``--init-from``).

    :param model: The model
    :param settings: Entries of ``ONLINE_KEYS``
    """
    for key, value in settings.items():
        if key == "self_imitation":  # the replay buffer's (rebuilt on load from replay_buffer_kwargs, so kept there too)
            model.replay_buffer.self_imitation = bool(value)
            model.replay_buffer_kwargs = {**model.replay_buffer_kwargs, "self_imitation": bool(value)}
            continue
        if not hasattr(model, key):  # (BC has no actor_bc_coef: a setting it does not take is not dropped silently)
            raise ValueError(f"{type(model).__name__} has no setting {key!r}")
        if key == "actor_ema_tau":  # the averaged actor starts from the checkpoint's actor
            model.set_actor_ema(value)
        else:
            setattr(model, key, value)  # (the next learn() keeps an assigned value and its online schedule)


def build_model(args: argparse.Namespace, env: gym.Env, demos: str) -> Any:
    overrides = json.loads(args.kwargs)
    base = {"policy_kwargs": {}} if args.class_defaults else BASE_KWARGS
    kwargs = {**base, **overrides}
    if "policy_kwargs" in overrides:
        kwargs["policy_kwargs"] = {**base["policy_kwargs"], **overrides["policy_kwargs"]}
    for key, module in (("activation_fn", nn), ("critic_activation_fn", nn), ("optimizer_class", th.optim)):
        if isinstance(kwargs["policy_kwargs"].get(key), str):  # a name in the JSON: "Tanh", "AdamW"
            kwargs["policy_kwargs"][key] = getattr(module, kwargs["policy_kwargs"][key])
    if isinstance(kwargs.get("train_freq"), list):
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    if args.encoder is not None:  # the paper's image agent: frozen encoder, latent cache, the study's MLP widths
        arch = kwargs["policy_kwargs"]["net_arch"]
        mode, checkpoint = ("random", None) if args.encoder == "random" else ("frozen", args.encoder)
        image_kwargs = image_policy_kwargs(mode, checkpoint, actor_arch=tuple(arch["pi"]), critic_arch=tuple(arch["qf"]))
        kwargs["policy_kwargs"] = {**kwargs["policy_kwargs"], **image_kwargs}
        kwargs["replay_buffer_class"] = LatentCacheReplayBuffer
    if args.algo == "bc":
        # the base settings BC takes, and every --kwargs entry (one BC does not take raises: nothing is dropped)
        bc_kwargs = {key: kwargs[key] for key in BC_KEYS if key in kwargs}
        bc_kwargs.update({key: value for key, value in overrides.items() if key != "policy_kwargs"})
        bc_kwargs["policy_kwargs"] = kwargs["policy_kwargs"]  # the same actor (the critic entries are ignored)
        return ALGOS["bc"]("MultiInputPolicy", env, demos=demos, seed=args.seed, **bc_kwargs)
    return ALGOS[args.algo]("MultiInputPolicy", env, demos=demos, seed=args.seed, **kwargs)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    th.set_num_threads(args.threads)
    keep_freed_memory()
    env_kwargs = json.loads(args.env_kwargs)
    quality = "" if args.demo_quality == "ph" else "mh_"
    demos = ensure_demos(
        args.demos or f"demos/{args.env}_{quality}{args.n_demos}.hdf5",
        args.env,
        env_kwargs,
        n=args.n_demos,
        seed=args.demo_seed,
        quality=args.demo_quality,
        verbose=0,
    )
    env = gym.make(args.env, **env_kwargs)
    env.reset(seed=args.seed)
    eval_env = gym.make(args.env, **env_kwargs)
    resumed = args.checkpoint is not None and bool(list_checkpoints(args.checkpoint))
    if args.init_from is not None:
        model = resume_from(args.init_from, env=env)
        set_online_settings(model, json.loads(args.kwargs))
    else:
        model = resume_from(args.checkpoint, env=env) if resumed else build_model(args, env, demos)
    model.set_logger(configure(None, []))
    checkpointer = None
    if args.checkpoint is not None:  # saved by hand after each offline evaluation, the newest one kept
        checkpointer = AtomicCheckpointCallback(10**12, args.checkpoint, save_replay_buffer=False, keep=1)
        checkpointer.init_callback(model)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    start = time.time()

    def record_eval(phase: str, offline_steps: int, result: dict[str, Any]) -> None:
        sampled = stochastic_evaluation(model, eval_env, args.eval_episodes, args.eval_seed) if args.eval_stochastic else {}
        record = evaluation_record(
            args.name,
            args.algo,
            args.env,
            args.seed,
            phase,
            offline_steps,
            result,
            model,
            wall_s=round(time.time() - start, 1),
            kwargs=args.kwargs,
            **({"init_from": args.init_from} if args.init_from else {}),
            **sampled,
        )
        append_record(args.out, record)
        extra = "" if record["train_success"] is None else f" train_success={record['train_success']:.2f}"
        if sampled:
            extra += f" success_stochastic={sampled['success_stochastic']:.2f}"
        print(
            f"[study] {args.name} seed={args.seed} {phase} offline={offline_steps} attempts={record['attempts']} "
            f"success={record['success']:.2f} p_stop={record['p_stop']:.2f} return={record['mean_return']:.1f}{extra} "
            f"q_data/pi/uniform={_fmt(record.get('q_data'))}/{_fmt(record.get('q_pi'))}/{_fmt(record.get('q_uniform'))} "
            f"ent={_fmt(record.get('ent_coef'), 3)} action_mse={_fmt(sum(record['action_error']), 3)} "
            f"align_xy={_fmt(_mean2(record.get('grad_alignment')))}{_last_dimension(record)} wall={record['wall_s']}s",
            flush=True,
        )

    evals = sorted(set(args.offline_evals or [args.offline_steps]))
    source = args.init_from or (args.checkpoint if resumed else None)  # the checkpoint the model came from
    done = model._offline_steps_done if source else 0  # (a resumed run's earlier evaluations are in --out)
    if source:
        how = "started" if args.init_from else "resumed"
        print(f"[study] {args.name} seed={args.seed} {how} from {source} at offline={done}", flush=True)
    if args.init_from is not None and max(evals) < done:
        raise SystemExit(f"--init-from: the checkpoint has {done} offline steps, past --offline-steps / --offline-evals")
    callback = HeldOutEvalCallback(
        eval_env,
        eval_every=args.eval_every,
        n_eval_episodes=args.eval_episodes,
        seed=args.eval_seed,
        max_episodes=args.episodes,
        on_eval=lambda result: record_eval("online" if result["episodes"] > 0 else "offline", done, result),
    )
    callback.init_callback(model)
    for step in evals:
        if step < done or (step == done and resumed):  # (--init-from: its checkpoint's own point evaluated again)
            continue
        if step > done:
            model.learn_offline(step - done) if args.algo != "bc" else model.learn(step - done)
            done = step
        callback.evaluate()
        if checkpointer is not None:
            checkpointer.save()
    if args.episodes > 0 and args.algo != "bc":
        model.learn(total_timesteps=10 * 60 * args.episodes, callback=callback)
        callback.evaluate()
    if args.save_model is not None:  # (e.g. to evaluate the online policy again: scripts/evaluate.py --stochastic)
        save_model_atomic(model, args.save_model)


if __name__ == "__main__":
    main()

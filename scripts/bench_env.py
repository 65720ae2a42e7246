"""
Steps per second of ``VacuumGrasp-v0`` on one core, with image and with state observations, and the cost of the
wrist camera's render with shadows and multisampling off (as the env renders) against MuJoCo's defaults.

Each figure is given per second of wall-clock time and per second of this process's CPU time (all its threads);
the second is what one free core would give when the machine is shared.

Example::

    python scripts/bench_env.py --steps 3000
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's software renderer too
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import gymnasium as gym
import mujoco

from sb3_simplified_q.envs import make_demonstrator  # registers the envs


def steps_per_second(obs_mode: str, n_steps: int, policy: str, seed: int = 0) -> tuple[float, float]:
    """
    Time ``n_steps`` env steps (resets included) under a random or the scripted policy.

    :param obs_mode: ``"image"`` or ``"state"``
    :param n_steps: Number of steps
    :param policy: ``"random"`` or ``"demonstrator"`` (its own cost included)
    :param seed: Seed of the first reset and of the actions
    :return: Steps per second of wall-clock time and of CPU time
    """
    env = gym.make("VacuumGrasp-v0", obs_mode=obs_mode)
    env.action_space.seed(seed)
    act = make_demonstrator(env, seed=seed) if policy == "demonstrator" else None
    obs, _ = env.reset(seed=seed)
    start, cpu_start = time.perf_counter(), time.process_time()
    for k in range(n_steps):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample() if act is None else act(obs))
        if terminated or truncated:
            obs, _ = env.reset(seed=seed + k + 1)
            if act is not None:
                act.reset()
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    env.close()
    return n_steps / elapsed, n_steps / cpu


def render_ms(shadows_and_multisampling: bool, n_renders: int) -> tuple[float, float]:
    """
    Milliseconds per 64x64 wrist-camera render, as the env renders or with MuJoCo's default shadows (4096) and
    multisampling (4 samples).

    :param shadows_and_multisampling: Turn MuJoCo's defaults back on
    :param n_renders: Number of renders to time
    :return: Mean milliseconds of wall-clock time and of CPU time per render
    """
    env = gym.make("VacuumGrasp-v0").unwrapped
    env.reset(seed=0)
    model = env.model
    if shadows_and_multisampling:
        model.vis.quality.shadowsize, model.vis.quality.offsamples = 4096, 4
        model.light_castshadow[:] = 1
    renderer = mujoco.Renderer(model, 64, 64)
    for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
        renderer.scene.flags[flag] = shadows_and_multisampling
    for _ in range(10):  # warm up
        renderer.update_scene(env.data, camera="wrist")
        renderer.render()
    start, cpu_start = time.perf_counter(), time.process_time()
    for _ in range(n_renders):
        renderer.update_scene(env.data, camera="wrist")
        renderer.render()
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    renderer.close()
    env.close()
    return 1000.0 * elapsed / n_renders, 1000.0 * cpu / n_renders


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=3000, help="Env steps per measurement")
    args = parser.parse_args(argv)
    results: dict[str, float] = {}
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    for policy in ("random", "demonstrator"):
        for obs_mode in ("image", "state"):
            wall, cpu = steps_per_second(obs_mode, args.steps, policy)
            results[f"{obs_mode}/{policy}"], results[f"{obs_mode}/{policy}/cpu"] = wall, cpu
            print(
                f"VacuumGrasp-v0 obs_mode={obs_mode:5s} policy={policy:12s}: {wall:6.0f} steps/s ({cpu:6.0f} per CPU second)"
            )
    for on in (False, True):
        key = "render_ms/" + ("defaults" if on else "env")
        results[key], results[key + "/cpu"] = render_ms(on, 20 if on else args.steps)  # the defaults are slow in software
        label = "MuJoCo defaults (shadows 4096, 4 samples)" if on else "env (shadows and multisampling off)"
        print(f"wrist render 64x64, {label:42s}: {results[key]:8.3f} ms ({results[key + '/cpu']:8.3f} ms CPU)")
    image, image_cpu = results["image/random"], results["image/random/cpu"]
    print(
        f"image obs: {image:.0f} steps/s ({image_cpu:.0f} per CPU second) = {60 / image:.3f} s ({60 / image_cpu:.3f} s CPU) "
        "per 60-step attempt; target >= 300 steps/s, < 0.2 s"
    )
    return results


if __name__ == "__main__":
    main()

"""
Gradient updates per second of the learners, measured in one run so that the ratios share the machine's load.

[a] low-dim observations: SimplifiedQ vs SB3's SAC vs sb3-contrib's CrossQ, same widths and batch size.
[b] image task (64x64x3 image + proprio + vacuum), batch 256: SB3's SAC with MultiInputPolicy defaults (NatureCNN)
    vs SimplifiedQ with a frozen encoder and the latent cache (at SAC's widths and at the paper's widths). Both
    buffers are filled the same way, one env transition at a time through ``replay_buffer.add``, and that insertion
    is timed: the latent cache pays its encoder there (in batches of its queued steps), SAC inside every update. The
    ratios count, per update, the update plus the insertion of one transition (one update per env step, the paper's UTD).
[c] the paper's block: 60 updates at batch 512, actor 64x64 tanh, twin 2048x2048 ReLU critics, frozen encoder + cache;
    end to end (E2E, an encoder each for actor and critic), timed over fewer updates and scaled to 60; a torch profile
    of the bf16 update (the float32 one without native bf16), its CPU time by op group.
[d] bf16 autocast vs float32 on the same blocks, Bf16CopyAdam (the critic's optimiser under bf16: one compiled pass
    that steps the weights and writes their bf16 copy) vs Adam's fused step and a cast of the weights, on the paper
    block (printed only when [c] runs, whose timings it reads); the batched critic ensemble vs a loop over critics; the
    NTK gram penalty's one-product gradient vs autograd of its pair form; the latent cache's encoding of one frame in
    float32 and in bf16 (``mixed_precision="bf16"``), alone and per frame in a batch of 60 (an attempt's frames, as the
    queued insertion encodes them).
[f] the robomimic study's updates (Lift: 19-d observations, 7-d actions), batch 256, the study's networks (actor 64x64
    tanh, critics 256x256 ReLU): BC, CQL (target critic), Simplified Q with each CQL form (``"weighted"``, ``"margin"``,
    the released ``"robomimic"`` form with 10 and with 3 actions per proposal), against SB3's SAC at the same widths.
[e] kernels: PyTorch's bf16 tanh vs tanh through float32; a bf16 critic layer + ReLU as baddbmm then relu vs oneDNN's
    fused product; the image encoder in the standard layout vs channels-last; the encoder's modules vs its fused
    convolutions (no gradients: a frozen encoder's inference), float32 and its bf16 copy.

The script calls ``keep_freed_memory`` first; ``--default-allocator`` leaves glibc malloc's defaults (run it both ways
to compare: malloc's state cannot be reset within one process). Elsewhere only ``train()`` is timed (sampling
included), on buffers filled with random data beforehand. FLOP counts are analytic (``paper_block_gflop``), not
measured.

Example::

    python scripts/bench_learner.py --threads 2
"""

from __future__ import annotations

import argparse
import copy
import os
import tempfile
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib import CrossQ
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure
from torch import nn

from sb3_simplified_q import BC, CQL, SimplifiedQ
from sb3_simplified_q.common.extractors import ImageEncoder, image_policy_kwargs, save_encoder
from sb3_simplified_q.common.performance import keep_freed_memory, native_bf16
from sb3_simplified_q.common.regularizers import _off_diagonal_squared_sum, ntk_gram_penalty
from sb3_simplified_q.data.datasets import DemoDataset, Episode
from sb3_simplified_q.data.latent_cache import LatentCacheReplayBuffer
from sb3_simplified_q.simplified_q.policies import EnsembleLinear, _CpuBf16Tanh, make_feature_trunk

#: The paper's update (CQL penalty, beta 0.2, 3-step returns, no target critic): what "auto" gives with demos, set here
#: explicitly (the benchmark calls train() without learn(), where "auto" would keep SAC's target critic)
PAPER: dict = {"cql_alpha": 1.0, "ntk_coef": 0.2, "n_steps": 3, "use_target_network": False}
CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16")


class BenchEnv(gym.Env):
    """Spaces of the grasp task (``image=True``: 64x64x3 image, 13-d proprio, vacuum) or a low-dim task; 7-d actions."""

    def __init__(self, image: bool, obs_dim: int = 19):
        super().__init__()
        if image:
            self.observation_space = spaces.Dict(
                {
                    "image": spaces.Box(0, 255, (64, 64, 3), np.uint8),
                    "proprio": spaces.Box(-np.inf, np.inf, (13,), np.float32),
                    "vacuum": spaces.Box(0.0, 1.0, (1,), np.float32),
                }
            )
        else:
            self.observation_space = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (7,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def cpu_features() -> str:
    flags: set[str] = set()
    if os.path.exists("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as cpuinfo:
            flags = next((set(line.split(":")[1].split()) for line in cpuinfo if line.startswith("flags")), set())
    found = [flag for flag in CPU_FLAGS if flag in flags]
    return f"torch {th.__version__}, kernels {th.backends.cpu.get_cpu_capability()}, CPU flags {' '.join(found) or 'n/a'}"


def matmul_gflops(dtype: th.dtype, size: tuple[int, int, int] = (1536, 2048, 2048), repeats: int = 5) -> float:
    """Best throughput of one ``(m, k) @ (k, n)`` matrix product (bf16 goes to oneDNN's AMX kernels where the CPU has them)."""
    m, k, n = size
    a, b = th.randn(m, k).to(dtype), th.randn(k, n).to(dtype)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * m * k * n / best / 1e9


def paper_block_gflop(batch: int = 512, width: int = 2048, input_dim: int = 64 + 13 + 1 + 7, n_critics: int = 2) -> float:
    """
    Floating-point work of one update of the paper's block (GFLOP): critic forward + backward over the 3B rows
    [(s, a); (s, a_u); (s_n, a_n)], the NTK Gram matrix of 2B rows (forward + backward) and the actor's pass through the
    critics (forward + backward over B rows); the actor's own 64-wide MLP is negligible.
    """
    row = 2 * (input_dim * width + width * width)  # forward FLOPs of one critic on one row
    critic = n_critics * 3 * batch * row * 3
    gram = n_critics * (2 * batch) ** 2 * width * 2 * 2
    actor = n_critics * batch * row * 3
    return (critic + gram + actor) / 1e9


def counted_gflop(model) -> float:
    """
    Floating-point work of one update of ``model`` (GFLOP), counted by ``torch.utils.flop_counter.FlopCounterMode``
    (its matrix products; the update runs, so the model takes one more step).
    """
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        model.train(gradient_steps=1, batch_size=model.batch_size)
    return counter.get_total_flops() / 1e9


def random_episodes(space: spaces.Space, n_transitions: int, length: int = 60, seed: int = 0) -> DemoDataset:
    """Random episodes (channel-last images, as an env gives them) to fill the demo store in bulk."""
    rng = np.random.default_rng(seed)
    keys = space.spaces if isinstance(space, spaces.Dict) else {"obs": space}
    episodes = []
    for _ in range(max(1, n_transitions // length)):
        frames = {
            key: rng.integers(0, 256, (length + 1, *box.shape), dtype=np.uint8)
            if box.dtype == np.uint8
            else rng.uniform(0, 1, (length + 1, *box.shape)).astype(np.float32)
            for key, box in keys.items()
        }
        episodes.append(
            Episode(
                observations={k: v[:-1] for k, v in frames.items()},
                next_observations={k: v[1:] for k, v in frames.items()},
                actions=rng.uniform(-1, 1, (length, 7)).astype(np.float32),
                rewards=rng.standard_normal(length).astype(np.float32),
                dones=np.zeros(length, bool),
            )
        )
    return DemoDataset(episodes)


def fill_online(model, n_transitions: int) -> float:
    """
    Fill a replay buffer step by step with random transitions (as the model's env gives them).

    :return: Seconds per transition spent in ``replay_buffer.add`` (the env's own time excluded), and in the read
        that stores the steps the latent cache still queues (``LatentCacheReplayBuffer``'s batched insertion)
    """
    env = model.get_env()
    obs = env.reset()
    spent = 0.0
    for _ in range(n_transitions):
        action = np.array([env.action_space.sample()])
        next_obs, reward, done, infos = env.step(action)
        start = time.perf_counter()
        model.replay_buffer.add(obs, next_obs, action, reward, done, infos)
        spent += time.perf_counter() - start
        obs = next_obs
    start = time.perf_counter()
    model.replay_buffer.size()
    return (spent + time.perf_counter() - start) / n_transitions


def prepared(model, n_transitions: int):
    """The model with a filled buffer and a silent logger."""
    if hasattr(model.replay_buffer, "add_demos"):
        model.replay_buffer.add_demos(random_episodes(model.env.envs[0].observation_space, n_transitions))
    else:
        fill_online(model, n_transitions)
    model.set_logger(configure(None, []))
    return model


def seconds_per_update(models: dict[str, object], n_updates: dict[str, int], repeats: int) -> dict[str, float]:
    """Best time per update over ``repeats`` rounds, the models interleaved within each round (after a warm-up)."""
    best = dict.fromkeys(models, float("inf"))
    for model in models.values():
        model.train(gradient_steps=2, batch_size=model.batch_size)
    for _ in range(repeats):
        for name, model in models.items():
            start = time.perf_counter()
            model.train(gradient_steps=n_updates[name], batch_size=model.batch_size)
            best[name] = min(best[name], (time.perf_counter() - start) / n_updates[name])
    return best


def best_seconds(run: Callable[[], object], repeats: int, calls: int) -> float:
    """Best time per call of ``run`` over ``repeats`` rounds of ``calls`` calls (after one warm-up call)."""
    run()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            run()
        best = min(best, (time.perf_counter() - start) / calls)
    return best


#: Profiler op names -> the groups ``profile_shares`` reports
PROFILE_GROUPS = {
    "matmul": ("aten::bmm", "aten::baddbmm", "aten::mm", "aten::addmm", "aten::matmul", "mkldnn::_linear_pointwise"),
    "casts": ("aten::copy_", "aten::_to_copy"),
    # (a compiled graph run inside an optimiser's step is Bf16CopyAdam's pass: see profile_shares)
    "Adam": ("aten::_foreach", "aten::_fused_adam", "aten::lerp", "aten::addcdiv", "aten::addcmul", "aten::sqrt"),
    "compiled heads/Gram kernels": ("## Call Compiled",),
    "cat/stack": ("aten::cat", "aten::stack"),
    "relu": ("aten::relu", "aten::clamp_min", "aten::threshold_backward"),
}


def profile_shares(model, n_updates: int) -> list[str]:
    """Shares of self CPU time of ``n_updates`` updates by op group (``PROFILE_GROUPS``; the rest is "other")."""
    from torch.profiler import ProfilerActivity, profile

    model.train(gradient_steps=1, batch_size=model.batch_size)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        model.train(gradient_steps=n_updates, batch_size=model.batch_size)
    totals = dict.fromkeys([*PROFILE_GROUPS, "other"], 0.0)
    for event in prof.events():
        group = next((g for g, prefixes in PROFILE_GROUPS.items() if event.name.startswith(prefixes)), "other")
        if group == "compiled heads/Gram kernels" and _inside(event, "Optimizer.step"):
            group = "Adam"
        totals[group] += event.self_cpu_time_total
    whole = sum(totals.values())
    return [f"{group} {100 * t / whole:.0f}%" for group, t in totals.items()]


def _inside(event: Any, prefix: str) -> bool:
    """Whether a profiler event runs inside one whose name starts with ``prefix``."""
    parent = event.cpu_parent
    while parent is not None:
        if parent.name.startswith(prefix):
            return True
        parent = parent.cpu_parent
    return False


def autocast_to(dtype: th.dtype | None) -> th.autocast:
    """CPU autocast to ``dtype`` (``None``: disabled, float32)."""
    return th.autocast("cpu", dtype=dtype or th.float32, enabled=dtype is not None)


def precision_name(dtype: th.dtype | None) -> str:
    """How the lines name an autocast dtype (``None``: float32)."""
    return "bf16" if dtype is not None else "fp32"


def trunk_seconds(make: Callable[[], nn.Module], batch: int, input_dim: int, dtype: th.dtype | None, repeats: int) -> float:
    """Best time of a forward + backward pass of a critic trunk."""
    trunk, x = make(), th.randn(batch, input_dim)

    def run() -> None:
        with autocast_to(dtype):
            out = trunk(x)
        out.float().sum().backward()

    return best_seconds(run, repeats, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--e2e-updates", type=int, default=3, help="updates timed in E2E mode (scaled to 60)")
    parser.add_argument("--skip", nargs="*", default=[], choices=["a", "b", "c", "d", "e", "f"])
    parser.add_argument("--default-allocator", action="store_true", help="leave glibc malloc's defaults throughout")
    parser.add_argument(
        "--bf16",
        choices=["auto", "on", "off"],
        default="auto",
        help="time the bf16 variants; auto: only where the CPU runs bf16 natively (an AVX2 CPU emulates it, ~20x slower)",
    )
    parser.add_argument(
        "--block-updates", type=int, default=60, help="updates timed on the paper block (scaled to 60); fewer on a slow CPU"
    )
    args = parser.parse_args()
    bf16 = args.bf16 == "on" or (args.bf16 == "auto" and native_bf16("cpu"))
    dtypes = (None, th.bfloat16) if bf16 else (None,)  # the autocast dtypes timed (None: float32)
    th.set_num_threads(args.threads)
    allocator = not args.default_allocator and keep_freed_memory()
    print(
        f"cpu: {cpu_features()}; {args.threads} threads; load average {os.getloadavg()[0]:.1f} at start; "
        f"malloc: {'keep_freed_memory' if allocator else 'glibc defaults'}"
    )
    fp32_rate = matmul_gflops(th.float32)
    if bf16:
        bf16_rate = matmul_gflops(th.bfloat16)
        print(
            f"matmul 1536x2048x2048: fp32 {fp32_rate:.0f} GFLOP/s, bf16 {bf16_rate:.0f} GFLOP/s ({bf16_rate / fp32_rate:.1f}x)"
        )
    else:
        print(
            f"matmul 1536x2048x2048: fp32 {fp32_rate:.0f} GFLOP/s; the bf16 variants are not timed: this CPU has no native "
            "bf16 kernels (no AVX-512, AVX512-BF16 or AMX), PyTorch emulates bf16 here (--bf16 on times them anyway)"
        )
    rep = args.repeats
    workdir = tempfile.mkdtemp()
    checkpoint = os.path.join(workdir, "encoder.pt")
    save_encoder(checkpoint, ImageEncoder((3, 64, 64)))  # weights do not matter for timing

    if "a" not in args.skip:
        width, batch = [256, 256], 256
        env = BenchEnv(image=False)
        models = {
            "SimplifiedQ": SimplifiedQ(
                "MlpPolicy", env, batch_size=batch, policy_kwargs=dict(net_arch=width, mixed_precision=None), seed=0, **PAPER
            ),
            "SAC": SAC("MlpPolicy", env, batch_size=batch, policy_kwargs=dict(net_arch=width), seed=0),
            "CrossQ": CrossQ("MlpPolicy", env, batch_size=batch, policy_kwargs=dict(net_arch=width), seed=0),
        }
        if bf16:
            models["SimplifiedQ-bf16"] = SimplifiedQ(
                "MlpPolicy", env, batch_size=batch, policy_kwargs=dict(net_arch=width, mixed_precision="bf16"), seed=0, **PAPER
            )
        models = {name: prepared(model, 3000) for name, model in models.items()}
        times = seconds_per_update(models, dict.fromkeys(models, 50), rep)
        rates = " | ".join(f"{name} {1 / t:.0f}" for name, t in times.items())
        sq = times["SimplifiedQ"]
        ratios = [f"SimplifiedQ/SAC {times['SAC'] / sq:.2f}x", f"SimplifiedQ/CrossQ {times['CrossQ'] / sq:.2f}x"]
        work = {name: counted_gflop(models[name]) for name in ("SimplifiedQ", "SAC")}
        ratios.append(
            f"counted work per update SimplifiedQ {work['SimplifiedQ']:.2f} / SAC {work['SAC']:.2f} GFLOP "
            f"({work['SimplifiedQ'] / work['SAC']:.2f}x), achieved {work['SimplifiedQ'] / sq:.1f} / "
            f"{work['SAC'] / times['SAC']:.1f} GFLOP/s"
        )
        if bf16:
            ratios += [
                f"SimplifiedQ-bf16/SAC {times['SAC'] / times['SimplifiedQ-bf16']:.2f}x",
                f"SimplifiedQ-bf16/SimplifiedQ {sq / times['SimplifiedQ-bf16']:.2f}x",
            ]
        print(f"[a] low-dim (obs 19, act 7), widths 256x256, batch {batch}, updates/s: {rates}; " + ", ".join(ratios))

    image_env = BenchEnv(image=True)

    def frozen(
        batch: int, optimizer_kwargs: dict | None = None, optimizer_class: type = th.optim.Adam, **kwargs
    ) -> SimplifiedQ:
        kwargs.setdefault("mixed_precision", None)  # float32 unless asked ("auto" would pick by the CPU)
        policy_kwargs = image_policy_kwargs("frozen", checkpoint, **kwargs)
        policy_kwargs.update(optimizer_class=optimizer_class, optimizer_kwargs=optimizer_kwargs or {})
        return SimplifiedQ(
            "MultiInputPolicy",
            image_env,
            batch_size=batch,
            buffer_size=5000,
            policy_kwargs=policy_kwargs,
            replay_buffer_class=LatentCacheReplayBuffer,
            seed=0,
            **PAPER,
        )

    if "b" not in args.skip:
        batch = 256
        models = {
            "SAC": SAC("MultiInputPolicy", image_env, batch_size=batch, buffer_size=5000, seed=0),
            "SQ-frozen-cache-256": frozen(batch, actor_arch=(256, 256), critic_arch=(256, 256)),
            "SQ-frozen-cache-paper": frozen(batch),
        }
        if bf16:
            models["SQ-frozen-cache-256-bf16"] = frozen(
                batch, actor_arch=(256, 256), critic_arch=(256, 256), mixed_precision="bf16"
            )
            models["SQ-frozen-cache-paper-bf16"] = frozen(batch, mixed_precision="bf16")
        insert = {}
        for name, model in models.items():
            insert[name] = fill_online(model, 2000)
            model.set_logger(configure(None, []))
        n_updates = {"SAC": 10, "SQ-frozen-cache-256": 50, "SQ-frozen-cache-256-bf16": 50}
        n_updates.update({"SQ-frozen-cache-paper": 5, "SQ-frozen-cache-paper-bf16": 10})
        times = seconds_per_update(models, n_updates, rep)
        total = {name: times[name] + insert[name] for name in models}
        rates = " | ".join(f"{name} {1 / t:.1f}" for name, t in times.items())
        costs = " | ".join(f"{name} {1e3 * insert[name]:.2f}" for name in models)
        ratios = ", ".join(f"{name}/SAC {total['SAC'] / t:.1f}x" for name, t in total.items() if name != "SAC")
        work = {name: counted_gflop(models[name]) for name in ("SAC", "SQ-frozen-cache-256")}
        print(
            f"[b] image, batch {batch}, both buffers filled through add(): updates/s {rates}; insertion ms/transition "
            f"{costs}; per update + one insertion: {ratios} (SAC: MultiInputPolicy defaults, NatureCNN, 256x256); "
            f"counted work per update SAC {work['SAC']:.2f} / SQ-frozen-cache-256 {work['SQ-frozen-cache-256']:.2f} GFLOP"
        )

    if "c" not in args.skip:
        batch = 512
        e2e_kwargs = dict(batch_size=batch, buffer_size=5000, seed=0, **PAPER)
        models = {
            "frozen-cache": frozen(batch),
            "e2e": SimplifiedQ(
                "MultiInputPolicy", image_env, policy_kwargs=image_policy_kwargs("e2e", mixed_precision=None), **e2e_kwargs
            ),
        }
        if bf16:
            models["frozen-cache-bf16"] = frozen(batch, mixed_precision="bf16")
            # Adam's math in Adam's fused kernel, the weights cast to bf16 after each step (AdamW without weight decay:
            # the policy gives Adam alone the Bf16CopyAdam pass)
            models["frozen-cache-bf16-adam"] = frozen(
                batch, optimizer_class=th.optim.AdamW, optimizer_kwargs=dict(weight_decay=0.0), mixed_precision="bf16"
            )
            models["e2e-bf16"] = SimplifiedQ(
                "MultiInputPolicy", image_env, policy_kwargs=image_policy_kwargs("e2e", mixed_precision="bf16"), **e2e_kwargs
            )
        models = {name: prepared(model, 2000) for name, model in models.items()}
        n_updates = {name: args.e2e_updates if name.startswith("e2e") else args.block_updates for name in models}
        times = seconds_per_update(models, n_updates, max(1, rep - 1))
        block = {name: 60 * t for name, t in times.items()}
        scaled = f" (scaled from {args.block_updates} updates)" if args.block_updates != 60 else ""
        if bf16:
            print(
                f"[c] paper block, 60 updates at batch {batch}, actor 64x64 tanh, twin critics 2048x2048 ReLU: "
                f"frozen + cache {block['frozen-cache']:.1f} s fp32, {block['frozen-cache-bf16']:.1f} s bf16{scaled} "
                f"(target: 10 s on 1 thread, 6 s on 2), {block['frozen-cache-bf16-adam']:.1f} s bf16 with Adam's fused step "
                "and a cast of the weights (no Bf16CopyAdam); "
                f"E2E {block['e2e']:.0f} s fp32, {block['e2e-bf16']:.0f} s bf16 (scaled from {args.e2e_updates} updates)"
            )
        else:
            print(
                f"[c] paper block, 60 updates at batch {batch}, actor 64x64 tanh, twin critics 2048x2048 ReLU: "
                f"frozen + cache {block['frozen-cache']:.1f} s fp32{scaled} (the targets, 10 s on 1 thread and 6 s on 2, "
                f"are for bf16); E2E {block['e2e']:.0f} s fp32 (scaled from {args.e2e_updates} updates)"
            )
        work = 60 * paper_block_gflop()
        floors = [f"{work / fp32_rate:.0f} s fp32"] + ([f"{work / bf16_rate:.0f} s bf16"] if bf16 else [])
        achieved = [f"{work / block[name]:.0f}" for name in ("frozen-cache", "frozen-cache-bf16") if name in block]
        print(
            f"[c] the frozen block is {work / 1e3:.1f} TFLOP (analytic count): at the matmul rates above its floor on this "
            f"machine is {', '.join(floors)}; achieved {' / '.join(achieved)} GFLOP/s"
        )
        if bf16 and "d" not in args.skip:  # ([d]'s comparison of the block's two precisions)
            print(
                f"[d] bf16 vs fp32 on the paper block: frozen + cache "
                f"{block['frozen-cache'] / block['frozen-cache-bf16']:.2f}x faster, "
                f"E2E {block['e2e'] / block['e2e-bf16']:.2f}x faster; Bf16CopyAdam vs Adam's fused step and the casts (bf16): "
                f"{block['frozen-cache-bf16-adam'] / block['frozen-cache-bf16']:.2f}x faster"
            )
        profiled = "frozen-cache-bf16" if bf16 else "frozen-cache"
        shares = profile_shares(models[profiled], n_updates=5 if bf16 else 2)
        print(
            f"[c] profile of the {'bf16' if bf16 else 'fp32'} frozen + cache update (share of CPU time): " + ", ".join(shares)
        )

    if "d" not in args.skip:
        input_dim = 64 + 13 + 1 + 7
        for widths, batch in (([2048, 2048], 3 * 512), ([256, 256], 3 * 256)):

            def batched(widths=widths) -> nn.Module:
                return make_feature_trunk(2, input_dim, widths, nn.ReLU)

            def loop(widths=widths) -> nn.Module:
                members = nn.ModuleList(
                    nn.Sequential(nn.Linear(input_dim, widths[0]), nn.ReLU(), nn.Linear(widths[0], widths[1]), nn.ReLU())
                    for _ in range(2)
                )
                return _Stack(members)

            line = []
            for dtype in dtypes:
                t_loop = trunk_seconds(loop, batch, input_dim, dtype, rep + 2)
                t_batched = trunk_seconds(batched, batch, input_dim, dtype, rep + 2)
                name = precision_name(dtype)
                line.append(f"{name} loop {t_loop * 1e3:.1f} ms, batched {t_batched * 1e3:.1f} ms ({t_loop / t_batched:.2f}x)")
            print(f"[d] twin critic trunk {widths[0]}x{widths[1]}, {batch} rows, forward + backward: " + "; ".join(line))
        z = (th.randn(2, 2 * 512, 2048) * 0.1).requires_grad_(True)  # [Phi(s, a_u); Phi(s_n, a_n)] of the paper's block
        ntk = {}
        for name, penalty in (
            ("pair form, autograd", lambda: _off_diagonal_squared_sum(z, z)),
            ("one product", lambda: ntk_gram_penalty(z)),
        ):
            for dtype in dtypes:

                def run(penalty=penalty, dtype=dtype) -> None:
                    with autocast_to(dtype):
                        value = penalty().sum()
                    value.backward()

                ntk[f"{name} {precision_name(dtype)}"] = best_seconds(run, rep + 2, 3)
        print(
            "[d] NTK gram penalty, 2 critics x 1024 rows x 2048, forward + backward: "
            + ", ".join(f"{name} {1e3 * t:.1f} ms" for name, t in ntk.items())
        )
        encode = {}
        for dtype in dtypes:
            name = "bf16 (mixed_precision)" if dtype is not None else "fp32"
            buffer = frozen(256, mixed_precision="bf16" if dtype is not None else None).replay_buffer
            frame = np.zeros((1, *buffer.image_observation_space["image"].shape), np.uint8)
            encode[name] = best_seconds(lambda buffer=buffer, frame=frame: buffer.latents("image", frame), rep + 2, 10)
            frames = np.repeat(frame, 60, axis=0)  # an attempt's frames, as the queued insertion encodes them
            encode[f"{name} in a batch of 60"] = best_seconds(lambda b=buffer, f=frames: b.latents("image", f), rep, 1) / 60
        print(
            f"[d] latent cache, encoding of one frame ({buffer.n_copies} images: it and its shifted copies; channels-last "
            "encoder, in bf16 a cached bf16 copy of it), alone and per frame in a batch: "
            + ", ".join(f"{name} {1e3 * t:.2f} ms" for name, t in encode.items())
        )
    if "e" not in args.skip:
        print("[e] " + "; ".join(kernel_lines(rep + 2, dtypes)))
    if "f" not in args.skip:
        print("[f] " + study_update_line(rep))
    print(f"load average {os.getloadavg()[0]:.1f} at the end")


def study_update_line(repeats: int, batch: int = 256) -> str:
    """Updates per second of the robomimic study's algorithms and CQL forms (block [f]), and their ratio to SAC."""
    env = BenchEnv(image=False)
    arch = {"net_arch": {"pi": [64, 64], "qf": [256, 256]}, "activation_fn": nn.Tanh, "critic_activation_fn": nn.ReLU}
    arch["mixed_precision"] = None  # float32, as SAC
    study = {"batch_size": batch, "seed": 0, "ent_coef": 0.01}
    forms = {
        "SQ weighted": {"cql_mode": "weighted"},
        "SQ margin": {"cql_mode": "margin"},
        "SQ robomimic K=10": {"cql_mode": "robomimic", "cql_n_actions": 10, "cql_target_gap": 5.0},
        "SQ robomimic K=3": {"cql_mode": "robomimic", "cql_n_actions": 3, "cql_target_gap": 5.0},
    }
    models = {
        "SAC": SAC("MlpPolicy", env, batch_size=batch, seed=0, policy_kwargs={"net_arch": arch["net_arch"]}),
        "BC": BC("MlpPolicy", env, batch_size=batch, seed=0, policy_kwargs=arch),
        "CQL margin": CQL("MlpPolicy", env, policy_kwargs=arch, cql_alpha=1.0, n_steps=3, cql_mode="margin", **study),
        **{name: SimplifiedQ("MlpPolicy", env, policy_kwargs=arch, **PAPER, **study, **form) for name, form in forms.items()},
    }
    models = {name: prepared(model, 3000) for name, model in models.items()}
    times = seconds_per_update(models, dict.fromkeys(models, 50), repeats)
    return "updates/s: " + " | ".join(f"{name} {1 / t:.0f} ({times['SAC'] / t:.2f}x SAC)" for name, t in times.items())


def kernel_lines(repeats: int, dtypes: tuple[th.dtype | None, ...] = (None, th.bfloat16)) -> list[str]:
    """
    The CPU kernels the bf16 path and the encoder choose between, each against its alternative (forward passes).

    :param dtypes: The autocast dtypes timed (``None``: float32; without ``torch.bfloat16``, float32's kernels alone)
    """
    lines = []
    if th.bfloat16 in dtypes:
        x = th.randn(256, 256).bfloat16()
        bf16_tanh = best_seconds(lambda: x.tanh(), repeats, 50)
        via_fp32 = best_seconds(lambda: _CpuBf16Tanh.apply(x), repeats, 50)
        lines.append(f"tanh of 256x256 bf16: bf16 kernel {1e6 * bf16_tanh:.0f} us, through float32 {1e6 * via_fp32:.0f} us")
        layer = EnsembleLinear(2, 2048, 2048)
        h = th.randn(2, 1536, 2048)
        with th.no_grad(), th.autocast("cpu", th.bfloat16):
            unfused = best_seconds(lambda: th.relu(layer(h)), repeats, 2)
            fused = best_seconds(lambda: layer(h, relu=True), repeats, 2)
        lines.append(
            f"EnsembleLinear 2x2048x2048 + ReLU on 1536 rows, bf16: baddbmm then relu {1e3 * unfused:.1f} ms, "
            f"oneDNN's fused product {1e3 * fused:.1f} ms"
        )
    encoder, standard = ImageEncoder((3, 64, 64)).eval(), ImageEncoder((3, 64, 64)).eval()
    standard.cnn.to(memory_format=th.contiguous_format)
    images = th.rand(5, 3, 64, 64)
    channels_last = images.contiguous(memory_format=th.channels_last)
    times = {}
    with th.no_grad():
        for dtype in dtypes:
            with autocast_to(dtype):
                times[dtype, "standard"] = best_seconds(lambda: standard.mlp(standard.cnn(images)), repeats, 10)
                times[dtype, "channels-last"] = best_seconds(lambda: encoder.mlp(encoder.cnn(channels_last)), repeats, 10)
    lines.append(
        "ImageEncoder on 5 images (the modules), standard / channels-last: "
        + ", ".join(
            f"{name} {1e3 * times[dtype, 'standard']:.2f} / {1e3 * times[dtype, 'channels-last']:.2f} ms"
            for dtype, name in zip(dtypes, ("fp32", "bf16 autocast"))
        )
    )
    # without gradients the encoder takes oneDNN's fused convolutions (ImageEncoder._fused_cnn); a frozen encoder under
    # bf16 runs its bf16 copy; 320 images are an insertion batch of the latent cache (64 frames and 4 shifts of each)
    batch = th.rand(320, 3, 64, 64).contiguous(memory_format=th.channels_last)
    fused_times = []
    with th.no_grad():
        for model in (encoder, copy.deepcopy(encoder).to(th.bfloat16))[: len(dtypes)]:
            x = batch.to(model.cnn[0].weight.dtype)
            modules = best_seconds(lambda m=model, x=x: m.mlp(m.cnn(x)), repeats, 2)
            fused_times.append((modules, best_seconds(lambda m=model, x=x: m(x), repeats, 2)))
    lines.append(
        "ImageEncoder on 320 images, channels-last, the modules / the fused convolutions: "
        + ", ".join(
            f"{name} {1e3 * modules:.1f} / {1e3 * fused:.1f} ms"
            for (modules, fused), name in zip(fused_times, ("fp32", "bf16 copy"))
        )
    )
    return lines


class _Stack(nn.Module):
    """Critics as a Python loop (the reference the batched ensemble is measured against)."""

    def __init__(self, members: nn.ModuleList):
        super().__init__()
        self.members = members

    def forward(self, x: th.Tensor) -> th.Tensor:
        return th.stack([member(x) for member in self.members])


if __name__ == "__main__":
    main()

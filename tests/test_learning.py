"""
Learning tests on a small task that terminates and has demos: the chain of ``tests.conftest.ChainEnv`` (8 states,
one-hot Box observation, reward 1 and termination at the right end, so that every true Q-value is in [0, 1]).

They fail for the right reasons: the first one if the NTK term does not reach the critic (Q then diverges as
without it), the second one if the offline phase does not learn from the demos.
"""

import numpy as np
import torch as th
from stable_baselines3.common.logger import configure

from sb3_simplified_q import SimplifiedQ
from tests.conftest import ChainEnv, chain_demos

N_STATES, HORIZON, SEEDS = 8, 20, (0, 1, 2)


def make_model(seed: int, env: ChainEnv | None = None, **kwargs) -> SimplifiedQ:
    """Simplified Q on the chain with two demos; every argument the tests depend on is explicit."""
    env = ChainEnv(N_STATES, HORIZON) if env is None else env
    args = dict(
        learning_rate=1e-3,
        online_learning_rate=None,  # learning_rate in both phases (the thresholds were measured so)
        batch_size=64,
        gamma=0.99,
        n_steps=1,
        ent_coef=0.05,
        cql_alpha=0.0,
        cql_mode="weighted",
        cql_n_actions=1,
        actor_bc_coef=0.0,
        ntk_coef=0.0,
        ntk_mode="gram",
        dr3_coef=0.0,
        use_target_network=False,
        deterministic_backup=True,
        learning_starts=0,
        train_freq=(1, "episode"),
        gradient_steps=20,
        offline_gradient_steps=0,
        policy_kwargs=dict(net_arch=[64, 64]),
        device="cpu",
    )
    model = SimplifiedQ("MlpPolicy", env, demos=chain_demos(env, n_episodes=2), seed=seed, **{**args, **kwargs})
    model.set_logger(configure(None, [""]))
    return model


def max_q(model: SimplifiedQ) -> float:
    """The largest Q-value of both critics over every state and 21 actions in [-1, 1]."""
    env = ChainEnv(N_STATES, HORIZON)
    obs = th.as_tensor(np.stack([env.obs(i) for i in range(N_STATES)]))
    with th.no_grad():
        return max(
            th.cat(model.critic(obs, th.full((N_STATES, 1), float(a))), dim=1).max().item() for a in np.linspace(-1, 1, 21)
        )


def success(model: SimplifiedQ, threshold: float = 0.0) -> bool:
    """Whether the deterministic policy reaches the goal (the chain is deterministic: one episode tells)."""
    env = ChainEnv(N_STATES, HORIZON, threshold=threshold)
    obs, _ = env.reset()
    for _ in range(HORIZON):
        action, _ = model.predict(obs, deterministic=True)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            return terminated
    return False


def wall_demos(env: ChainEnv):
    """A successful demo and a failed one that pushes against the left wall (its next state is its state) for 10 steps."""
    from sb3_simplified_q.data.datasets import DemoDataset, Episode

    frames = np.stack([env.obs(0)] * 11)
    wall = Episode(
        observations={"obs": frames[:-1]},
        next_observations={"obs": frames[1:]},
        actions=np.full((10, 1), -1.0, np.float32),
        rewards=np.zeros(10, np.float32),
        dones=np.zeros(10, bool),  # truncated: every transition bootstraps
    )
    return DemoDataset(episodes=[chain_demos(env).episodes[0], wall])


def q_peak(seed: int, ntk_coef: float, steps: int = 600, every: int = 50) -> float:
    """The largest ``max_q`` seen every ``every`` offline steps, without target network and without CQL."""
    model = make_model(
        seed, ntk_coef=ntk_coef, learning_rate=3e-3, cql_alpha=0.0, n_steps=1, use_target_network=False, return_floor=False
    )
    model.replay_buffer.reset()
    model.replay_buffer.add_demos(wall_demos(ChainEnv(N_STATES, HORIZON)))
    peak = 0.0
    for _ in range(steps // every):
        model.learn_offline(every, log_interval=0)
        peak = max(peak, max_q(model))
    return peak


def test_ntk_keeps_q_bounded_without_target_network():
    """
    Offline on a successful demo and a failed one that pushes against the wall (its next state is its state, so
    that the bootstrap at ``a_n = pi(s)`` co-adapts with ``Q(s, a)``), 1-step returns, gamma 0.99, lr 3e-3, no
    target network, no CQL, no Monte Carlo floor (it also bounds Q here: without the NTK term and with the floor the
    peaks are 1.12-1.32, seeds 0-2). Every true Q-value is at most 1.

    Measured peak of the largest Q over 600 steps, seeds 0-4: without the NTK term 2.37, 2.17, 1.34, 1.78, 1.42
    (it overshoots and oscillates rather than growing without bound on this small task); with ``ntk_coef=0.2``
    1.05, 1.10, 1.12, 1.10, 1.06. Thresholds: every NTK run below 1.25, the runs without it above 1.5 on average
    and above the NTK run of the same seed.
    """
    with_ntk = [q_peak(seed, ntk_coef=0.2) for seed in SEEDS]
    without = [q_peak(seed, ntk_coef=0.0) for seed in SEEDS]
    assert max(with_ntk) < 1.25, with_ntk
    assert np.mean(without) > 1.5, without
    assert all(a > b for a, b in zip(without, with_ntk)), (without, with_ntk)


def test_offline_phase_beats_no_offline_phase():
    """
    Simplified Q's own settings (CQL alpha 1, NTK 0.2, 3-step returns) on the chain where only ``action > 0.5``
    moves right, with two demos (action 1): after one online episode of 20 steps followed by 5 gradient steps,
    the deterministic policy reaches the goal after a 200-step offline phase and does not without it.

    Measured over seeds 0-5: 6/6 successes with the offline phase, 0/6 without.
    """
    results = {}
    for offline_steps in (0, 200):
        successes = []
        for seed in SEEDS:
            env = ChainEnv(N_STATES, HORIZON, threshold=0.5)
            model = make_model(
                seed,
                env=env,
                cql_alpha=1.0,
                ntk_coef=0.2,
                n_steps=3,
                gradient_steps=5,
                offline_gradient_steps=offline_steps,
            )
            model.learn(HORIZON)
            assert model._offline_steps_done == offline_steps
            successes.append(success(model, threshold=0.5))
        results[offline_steps] = successes
    assert all(results[200]), results
    assert not any(results[0]), results


def chain_value_error(seed: int, return_floor: bool, steps: int = 400) -> float:
    """
    Mean |Q(s, a_demo) - G(s)| over the states of a 40-state chain after ``steps`` offline gradient steps on two demos,
    with the class's ``"auto"`` settings with demos (margin CQL, NTK term, BC term, 3-step returns), batch 64.
    """
    env = ChainEnv(n_states=40, horizon=60)
    model = SimplifiedQ(
        "MlpPolicy",
        env,
        demos=chain_demos(env, 2),
        return_floor=return_floor,
        batch_size=64,
        policy_kwargs=dict(net_arch=[64, 64]),
        seed=seed,
        device="cpu",
    )
    model.set_logger(configure(None, [""]))
    model.learn_offline(steps)
    obs = th.as_tensor(np.stack([env.obs(i) for i in range(39)]))
    with th.no_grad():
        q = th.cat(model.critic(obs, th.ones(39, 1)), dim=1).min(dim=1).values.numpy()
    return float(np.abs(q - 0.99 ** (38 - np.arange(39))).mean())


def test_return_floor_brings_a_sparse_reward_to_the_first_states():
    """
    The reward is 38 steps from the start: without the floor the values are still far below the returns (and below 0 at
    the start) after 400 steps; with it they are close. Measured (seeds 0 / 1 / 2) after 400 steps: with the floor
    0.125 / 0.107 / 0.163, without 0.759 / 0.606 / 0.803.
    """
    assert chain_value_error(0, return_floor=True) < 0.25
    assert chain_value_error(0, return_floor=False) > 0.45

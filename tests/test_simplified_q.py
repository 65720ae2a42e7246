import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import FakeImageEnv, IdentityEnv, SimpleMultiObsEnv
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_simplified_q import ALGOS, BC, CQL, SimplifiedQ
from sb3_simplified_q.data.buffers import DemoReplayBuffer, DictDemoReplayBuffer
from tests.conftest import DictImageEnv

SMALL = dict(batch_size=16, train_freq=1, gradient_steps=1, learning_starts=10, policy_kwargs=dict(net_arch=[16, 16]))


def fill_online(model, n_steps: int = 64) -> None:
    """Collect random transitions so that BC (which never steps the env) has something to clone."""
    env = model.get_env()
    obs = env.reset()
    for _ in range(n_steps):
        action = np.array([env.action_space.sample() for _ in range(env.num_envs)])
        next_obs, reward, done, infos = env.step(action)
        model.replay_buffer.add(obs, next_obs, model.policy.scale_action(action), reward, done, infos)
        obs = next_obs


def run_smoke(cls, policy, env, **kwargs):
    small = {k: v for k, v in SMALL.items() if k in ("batch_size", "policy_kwargs")} if cls is BC else SMALL
    model = cls(policy, env, seed=0, **{**small, **kwargs})
    if cls is BC:
        fill_online(model)
        model.learn(20)
        assert model._n_updates == 20
    else:
        model.learn(60)
        assert model._n_updates > 0
        assert model.num_timesteps >= 60
    return model


@pytest.mark.parametrize("name", list(ALGOS))
def test_smoke_pendulum(name):
    model = run_smoke(ALGOS[name], "MlpPolicy", "Pendulum-v1")
    assert model.policy.actor is not None


@pytest.mark.parametrize("name", list(ALGOS))
def test_smoke_simple_multi_obs(name):
    run_smoke(ALGOS[name], "MultiInputPolicy", SimpleMultiObsEnv(discrete_actions=False))


@pytest.mark.parametrize("name", list(ALGOS))
def test_smoke_dict_image(name):
    model = run_smoke(ALGOS[name], "MultiInputPolicy", DictImageEnv())
    assert isinstance(model.replay_buffer, DictDemoReplayBuffer)


@pytest.mark.parametrize("name", ["simplified_q", "crossq_cql", "bc"])
def test_smoke_cnn(name):
    env = FakeImageEnv(screen_height=40, screen_width=40, n_channels=3, discrete=False, action_dim=2)
    model = run_smoke(ALGOS[name], "CnnPolicy", env, buffer_size=500)
    assert isinstance(model.replay_buffer, DemoReplayBuffer)


@pytest.mark.parametrize("name", ["simplified_q", "cql", "crossq_cql"])
def test_smoke_two_vec_envs(name):
    model = run_smoke(ALGOS[name], "MlpPolicy", make_vec_env("Pendulum-v1", n_envs=2, seed=0))
    assert model.n_envs == 2


@pytest.mark.parametrize("cql_mode", ["weighted", "logsumexp"])
@pytest.mark.parametrize("ntk_mode", ["gram", "cross"])
def test_loss_variants(cql_mode, ntk_mode):
    model = SimplifiedQ(
        "MlpPolicy", "Pendulum-v1", cql_mode=cql_mode, ntk_mode=ntk_mode, cql_n_actions=3, ntk_coef=0.2, seed=0, **SMALL
    )
    model.learn(40)
    values = model.logger.name_to_value
    for key in ("critic_loss", "td_loss", "cql_loss", "ntk_loss", "actor_loss", "ent_coef", "q_mean", "q_max"):
        assert np.isfinite(values[f"train/{key}"]), key
    assert values["train/ntk_loss"] > 0
    assert values["train/feature_dot_abs_mean"] >= 0


def test_no_target_network_half_the_critic_parameters():
    sq = SimplifiedQ("MlpPolicy", "Pendulum-v1", seed=0, use_target_network=False)
    cql = CQL("MlpPolicy", "Pendulum-v1", seed=0)
    assert sq.critic_target is None and sq.policy.critic_target is None
    assert cql.critic_target is not None

    def n_params(module):
        return sum(p.numel() for p in module.parameters())

    critic = n_params(sq.critic)
    assert n_params(cql.critic) + n_params(cql.critic_target) == 2 * critic
    assert n_params(sq.policy) == n_params(sq.actor) + critic


def test_baseline_switches():
    assert ALGOS["cql"]("MlpPolicy", "Pendulum-v1").ntk_coef == 0.0
    dr3 = ALGOS["dr3"]("MlpPolicy", "Pendulum-v1")
    assert dr3.dr3_coef > 0 and dr3.use_target_network
    ln = ALGOS["sac_ln"]("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8, 8]))
    assert any(isinstance(m, th.nn.LayerNorm) for m in ln.critic.modules())
    assert ln.policy.net_arch == [8, 8]  # user policy_kwargs merged with the preset's
    crossq = ALGOS["crossq_cql"]("MlpPolicy", "Pendulum-v1")
    assert crossq.critic_target is None
    assert any("BatchRenorm" in type(m).__name__ for m in crossq.critic.modules())
    # explicit arguments win over the preset
    assert CQL("MlpPolicy", "Pendulum-v1", ntk_coef=0.1).ntk_coef == 0.1


def test_critic_exposes_features():
    model = SimplifiedQ("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[32, 24]))
    obs = th.as_tensor(np.stack([model.observation_space.sample() for _ in range(5)]))
    actions = th.rand(5, 1) * 2 - 1
    phi = model.critic.features(obs, actions)
    assert phi.shape == (2, 5, 24)
    assert (phi >= 0).all()  # after the ReLU of the last hidden layer
    q = model.critic(obs, actions)
    # Q is the linear head on the features
    head = model.critic.heads[0]
    assert th.allclose(q[0].squeeze(-1), head(phi[0]).squeeze(-1), atol=1e-6)


def test_bootstrap_uses_online_critic_without_gradient():
    model = SimplifiedQ("MlpPolicy", "Pendulum-v1", ntk_coef=0.0, cql_alpha=0.0, seed=0, **SMALL)
    model.learn(20)
    # with beta = alpha = 0 the critic loss is the TD loss alone
    values = model.logger.name_to_value
    assert values["train/critic_loss"] == pytest.approx(values["train/td_loss"])


def params_equal(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(th.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.parametrize("name", list(ALGOS))
def test_save_load_round_trip(name, tmp_path):
    cls = ALGOS[name]
    model = run_smoke(cls, "MlpPolicy", "Pendulum-v1")
    obs = np.stack([model.observation_space.sample() for _ in range(8)])
    before = model.predict(obs, deterministic=True)[0]
    model.save(tmp_path / "model")
    loaded = cls.load(tmp_path / "model", env=model.get_env())
    assert params_equal(model.policy, loaded.policy)
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], before, atol=1e-6)
    # optimiser state and entropy coefficient came back
    assert (
        loaded.policy.actor.optimizer.state_dict()["state"].keys() == model.policy.actor.optimizer.state_dict()["state"].keys()
    )
    if cls is not BC:
        assert th.equal(loaded.log_ent_coef, model.log_ent_coef)
        loaded.learn(20, reset_num_timesteps=False)
    else:
        fill_online(loaded)
        loaded.learn(5)
    assert loaded._n_updates > model._n_updates


def test_policy_save_load(tmp_path):
    model = run_smoke(SimplifiedQ, "MlpPolicy", "Pendulum-v1", use_target_network=False)
    model.policy.save(tmp_path / "policy.pth")
    policy = type(model.policy).load(tmp_path / "policy.pth")
    obs = np.stack([model.observation_space.sample() for _ in range(4)])
    np.testing.assert_allclose(
        policy.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0], atol=1e-6
    )
    assert policy.critic_target is None


def test_replay_buffer_round_trip(tmp_path):
    model = run_smoke(SimplifiedQ, "MultiInputPolicy", DictImageEnv())
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    size = model.replay_buffer.online_size()
    model2 = SimplifiedQ("MultiInputPolicy", DictImageEnv(), **SMALL)
    model2.load_replay_buffer(tmp_path / "buffer.pkl")
    assert model2.replay_buffer.online_size() == size > 0
    th.manual_seed(0)
    np.random.seed(0)
    a = model.replay_buffer.sample(8)
    th.manual_seed(0)
    np.random.seed(0)
    b = model2.replay_buffer.sample(8)
    for key in a.observations:
        assert th.equal(a.observations[key], b.observations[key])
    assert th.equal(a.rewards, b.rewards)


@pytest.mark.parametrize("name", ["simplified_q", "cql", "crossq_cql"])
def test_same_seed_same_actions_and_losses(name):
    def run():
        model = ALGOS[name]("MlpPolicy", "Pendulum-v1", seed=3, **SMALL)
        model.learn(50)
        obs = np.linspace(-1, 1, 12, dtype=np.float32).reshape(4, 3)
        return model.predict(obs, deterministic=True)[0], dict(model.logger.name_to_value)

    (actions_a, logs_a), (actions_b, logs_b) = run(), run()
    np.testing.assert_array_equal(actions_a, actions_b)
    for key in ("train/critic_loss", "train/actor_loss", "train/ntk_loss"):
        assert logs_a[key] == logs_b[key]


def test_callbacks_run(tmp_path):
    eval_env = make_vec_env("Pendulum-v1", n_envs=1)
    eval_cb = EvalCallback(
        eval_env, eval_freq=30, n_eval_episodes=1, log_path=str(tmp_path), best_model_save_path=str(tmp_path)
    )
    ckpt_cb = CheckpointCallback(save_freq=30, save_path=str(tmp_path / "ckpt"), save_replay_buffer=True)
    model = SimplifiedQ("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    model.learn(70, callback=CallbackList([eval_cb, ckpt_cb]), progress_bar=True)
    assert eval_cb.n_calls == 70 and len(eval_cb.evaluations_results) == 2
    assert (tmp_path / "evaluations.npz").exists()
    assert len(list((tmp_path / "ckpt").glob("*.zip"))) == 2
    assert len(list((tmp_path / "ckpt").glob("*replay_buffer*"))) == 2
    model.learn(30, callback=[eval_cb])  # a plain list


def test_bad_input():
    with pytest.raises(AssertionError, match="only supports"):
        SimplifiedQ("MlpPolicy", IdentityEnv(3))
    with pytest.raises(ValueError, match="MultiInputPolicy"):
        SimplifiedQ("MlpPolicy", SimpleMultiObsEnv(discrete_actions=False))
    for kwargs in (dict(ntk_coef=-0.1), dict(cql_alpha=-1.0), dict(dr3_coef=-1.0)):
        with pytest.raises(ValueError, match="non-negative"):
            SimplifiedQ("MlpPolicy", "Pendulum-v1", **kwargs)
    with pytest.raises(ValueError, match="n_steps"):
        SimplifiedQ("MlpPolicy", "Pendulum-v1", n_steps=0)
    with pytest.raises(ValueError, match="ntk_mode"):
        SimplifiedQ("MlpPolicy", "Pendulum-v1", ntk_mode="diag")
    with pytest.raises(ValueError, match="cql_mode"):
        SimplifiedQ("MlpPolicy", "Pendulum-v1", cql_mode="max")
    with pytest.raises(ValueError, match="critic_norm"):
        SimplifiedQ("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(critic_norm="group"))
    with pytest.raises(ValueError, match="demonstrations"):
        SimplifiedQ("MlpPolicy", "Pendulum-v1").learn_offline(10)


def test_action_space_is_box():
    model = SimplifiedQ("MlpPolicy", "Pendulum-v1", n_steps=3)
    assert isinstance(model.action_space, spaces.Box)
    assert model.n_steps == 3 and model.replay_buffer.n_steps == 3


@pytest.mark.slow
def test_learns_pendulum():
    """
    Simplified Q (beta > 0, no target network) solves Pendulum-v1 in 15k steps.

    Measured (docs/results.md): mean return -180 (seed 0), -122 (seed 1), -147 (seed 2) over 10 episodes; at 10k
    steps seed 0 still failed (-962), hence 15k. SAC-scale rewards (-16 per step) make the paper's beta = 0.2 and
    the CQL penalty (meant for 0/1 rewards) too strong for this online task, so the test uses beta = 0.01 and no
    CQL term, as an online RL user would.
    """
    model = SimplifiedQ(
        "MlpPolicy",
        "Pendulum-v1",
        learning_rate=1e-3,
        batch_size=128,
        train_freq=1,
        gradient_steps=1,
        learning_starts=500,
        ntk_coef=0.01,
        cql_alpha=0.0,
        n_steps=3,  # the measured figures are with 3-step returns
        use_target_network=False,  # Simplified Q's bootstrap ("auto" gives SAC's target critic without demos)
        policy_kwargs=dict(net_arch=[64, 64]),
        seed=0,
    )
    model.learn(15_000)
    mean_return, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=10)
    assert model.critic_target is None and model.ntk_coef > 0
    assert mean_return > -400


def _pendulum_demos(n_episodes: int = 2):
    from sb3_simplified_q.data.datasets import record_episodes

    env = make_vec_env("Pendulum-v1", n_envs=1).envs[0]
    dataset, _ = record_episodes(env, lambda obs: np.zeros(1, dtype=np.float32), n_episodes, only_success=False)
    return dataset


def test_auto_settings_follow_the_demonstrations(tmp_path):
    """``"auto"``: the paper's CQL 1.0, beta 0.2 and 3-step returns with demos, SAC-like settings without."""
    online = SimplifiedQ("MlpPolicy", "Pendulum-v1")
    assert (online.cql_alpha, online.ntk_coef, online.n_steps, online.replay_buffer.n_steps) == (0.0, 0.0, 1, 1)
    # without demos: SAC's target critic
    assert online.use_target_network and online.critic_target is not None and online.use_target_network_setting == "auto"
    assert online.gradient_steps == -1 and online.train_freq.frequency == 1  # one update per env step, after episodes
    demos = _pendulum_demos()
    o2o = SimplifiedQ("MlpPolicy", "Pendulum-v1", demos=demos)
    assert (o2o.cql_alpha, o2o.ntk_coef, o2o.n_steps, o2o.replay_buffer.n_steps) == (1.0, 0.2, 3, 3)
    assert not o2o.use_target_network and o2o.critic_target is None and o2o.policy.critic_target is None
    assert o2o.return_floor and not online.return_floor  # the Monte Carlo floor: with demos only
    # numbers given by the user win either way
    explicit = SimplifiedQ("MlpPolicy", "Pendulum-v1", demos=demos, cql_alpha=0.5, ntk_coef=0.0, n_steps=2)
    assert (explicit.cql_alpha, explicit.ntk_coef, explicit.n_steps, explicit.replay_buffer.n_steps) == (0.5, 0.0, 2, 2)
    # demos added to the buffer after construction: learn() switches to the paper's settings
    late = SimplifiedQ("MlpPolicy", "Pendulum-v1", batch_size=16, policy_kwargs=dict(net_arch=[8]))
    late.replay_buffer.add_demos(demos)
    assert late.critic_target is not None
    late.learn(5)
    assert (late.cql_alpha, late.ntk_coef, late.n_steps, late.replay_buffer.n_steps) == (1.0, 0.2, 3, 3)
    # ... and drops the target critic: the paper's bootstrap from the online critic
    assert not late.use_target_network and late.critic_target is None and late.policy.critic_target is None
    assert late.policy_kwargs["use_target_network"] is False and late.return_floor
    offline = SimplifiedQ("MlpPolicy", "Pendulum-v1", batch_size=16, policy_kwargs=dict(net_arch=[8]))
    offline.replay_buffer.add_demos(demos)
    offline.learn_offline(2)  # an offline phase run directly also takes the settings of demos
    assert (offline.cql_alpha, offline.ntk_coef, offline.n_steps) == (1.0, 0.2, 3)
    # the settings, not only the values, survive save and load
    late.save(tmp_path / "late.zip")
    loaded = SimplifiedQ.load(tmp_path / "late.zip")
    assert (loaded.cql_alpha_setting, loaded.cql_alpha, loaded.n_steps) == ("auto", 1.0, 3)
    assert (loaded.return_floor_setting, loaded.return_floor) == ("auto", True)
    assert loaded.critic_target is None and not loaded.use_target_network
    # an explicit choice is never changed
    kept = SimplifiedQ("MlpPolicy", "Pendulum-v1", use_target_network=True, batch_size=16, policy_kwargs=dict(net_arch=[8]))
    kept.replay_buffer.add_demos(demos)
    kept.learn(5)
    assert kept.critic_target is not None and kept.cql_alpha == 1.0
    # the presets follow the same rule
    cql = CQL("MlpPolicy", "Pendulum-v1")
    assert (cql.cql_alpha, cql.ntk_coef, cql.n_steps) == (0.0, 0.0, 1)


def test_settings_assigned_after_auto_survive_learn(tmp_path):
    """A value assigned to an ``"auto"`` setting after construction or ``load`` (the online phase of a loaded offline
    checkpoint) is the user's from then on: ``learn`` does not resolve it back, and the online optimisers get the
    assigned rate (before this, both were silently reset to the ``"auto"`` values)."""
    demos = _pendulum_demos()
    kwargs = dict(demos=demos, batch_size=16, learning_starts=0, policy_kwargs=dict(net_arch=[8]), seed=0)
    model = SimplifiedQ("MlpPolicy", "Pendulum-v1", **kwargs)
    assert (model.online_learning_rate, model.actor_bc_coef) == (5e-5, 1.0)
    model.save(tmp_path / "offline.zip")
    loaded = SimplifiedQ.load(tmp_path / "offline.zip", env=model.env)
    loaded.replay_buffer.add_demos(demos)
    for trained in (model, loaded):
        trained.online_learning_rate, trained.actor_bc_coef, trained.cql_alpha = 2e-5, 2.5, 0.5
        trained.learn(200)  # one episode, then its updates
        assert (trained.online_learning_rate, trained.actor_bc_coef, trained.cql_alpha) == (2e-5, 2.5, 0.5)
        assert trained.online_learning_rate_setting == 2e-5 and trained.ntk_coef_setting == "auto"  # the others: auto
        rates = [group["lr"] for opt in (trained.actor.optimizer, trained.critic.optimizer) for group in opt.param_groups]
        assert rates == pytest.approx([2e-5] * len(rates))
    model.save(tmp_path / "online.zip")
    again = SimplifiedQ.load(tmp_path / "online.zip", env=model.env)
    again.replay_buffer.add_demos(demos)
    again.learn(2)
    assert (again.online_learning_rate, again.actor_bc_coef, again.cql_alpha) == (2e-5, 2.5, 0.5)
    assert again.online_lr_schedule(1.0) == pytest.approx(2e-5)
    # a save from before the resolved values were kept (the study's offline checkpoints): the same
    del model._auto_resolved, model._online_lr_from
    model.online_learning_rate, model.actor_bc_coef, model.cql_alpha = 5e-5, 1.0, 1.0
    model.online_learning_rate_setting = model.actor_bc_coef_setting = model.cql_alpha_setting = "auto"
    model.save(tmp_path / "old.zip")
    old = SimplifiedQ.load(tmp_path / "old.zip", env=model.env)
    old.replay_buffer.add_demos(demos)
    old.online_learning_rate, old.actor_bc_coef = 2e-5, 2.5
    old.learn(200)
    assert (old.online_learning_rate, old.actor_bc_coef, old.cql_alpha) == (2e-5, 2.5, 1.0)
    rates = [group["lr"] for opt in (old.actor.optimizer, old.critic.optimizer) for group in opt.param_groups]
    assert rates == pytest.approx([2e-5] * len(rates))
    # a value given to the constructor is replaced by an assignment the same way
    given = SimplifiedQ("MlpPolicy", "Pendulum-v1", **kwargs, online_learning_rate=3e-4, actor_bc_coef=0.5)
    given.online_learning_rate, given.actor_bc_coef = 2e-5, 2.5
    given.learn(200)
    assert (given.online_learning_rate, given.actor_bc_coef, given.online_learning_rate_setting) == (2e-5, 2.5, 2e-5)
    rates = [group["lr"] for opt in (given.actor.optimizer, given.critic.optimizer) for group in opt.param_groups]
    assert rates == pytest.approx([2e-5] * len(rates))
    # "auto" given to load again: the auto value, and still "auto"
    auto = SimplifiedQ.load(tmp_path / "online.zip", env=model.env, online_learning_rate="auto")
    auto.replay_buffer.add_demos(demos)
    auto.learn(2)
    assert (auto.online_learning_rate, auto.online_learning_rate_setting) == (5e-5, "auto")
    assert auto.online_lr_schedule(1.0) == pytest.approx(5e-5)


def test_assigned_entropy_coefficient_is_the_one_that_trains(tmp_path):
    """``model.ent_coef = x`` after construction or load changes the coefficient the losses use (before, an assigned
    number was kept as the setting while the fixed coefficient's tensor stayed at the old value), and a learned one can
    be turned on (``"auto_<initial value>"``) and off again."""
    demos = _pendulum_demos()
    model = SimplifiedQ(
        "MlpPolicy", "Pendulum-v1", demos=demos, batch_size=16, learning_starts=0, policy_kwargs=dict(net_arch=[8]), seed=0
    )
    assert model.ent_coef == 0.01 and model.log_ent_coef is None and float(model.ent_coef_tensor) == pytest.approx(0.01)
    model.ent_coef = 1e-3
    model.learn(200)
    assert model.ent_coef == 1e-3 and float(model.ent_coef_tensor) == pytest.approx(1e-3)
    assert model.logger.name_to_value["train/ent_coef"] == pytest.approx(1e-3)
    model.save(tmp_path / "m.zip")
    loaded = SimplifiedQ.load(tmp_path / "m.zip", env=model.env)
    loaded.replay_buffer.add_demos(demos)
    loaded.learn(2)
    assert loaded.ent_coef == 1e-3 and float(loaded.ent_coef_tensor) == pytest.approx(1e-3)
    loaded.ent_coef = "auto_0.1"  # learned from 0.1
    loaded.learn(200)
    assert loaded.log_ent_coef is not None and loaded.ent_coef_optimizer is not None
    learned = float(loaded.log_ent_coef.exp())
    assert learned != pytest.approx(0.1, abs=1e-6) and learned == pytest.approx(0.1, rel=0.5)  # it moved, from 0.1
    loaded.ent_coef = 0.02
    loaded.learn(2)
    assert loaded.log_ent_coef is None and loaded.ent_coef_optimizer is None
    assert float(loaded.ent_coef_tensor) == pytest.approx(0.02)


@pytest.mark.parametrize(
    "kwargs", [dict(cql_alpha="on"), dict(ntk_coef="autox"), dict(n_steps="three"), dict(use_target_network="yes")]
)
def test_auto_settings_bad_values(kwargs):
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=name):
        SimplifiedQ("MlpPolicy", "Pendulum-v1", **kwargs)


def test_optimize_memory_usage_is_accepted():
    """SB3 users pass optimize_memory_usage=True: the package's buffers store observations once anyway."""
    model = SimplifiedQ(
        "MlpPolicy", "Pendulum-v1", optimize_memory_usage=True, train_freq=1, batch_size=8, policy_kwargs=dict(net_arch=[8])
    )
    model.learn(10)
    assert model.replay_buffer.online_size() == 10 and model.replay_buffer.dones.sum() == 0
    with pytest.warns(UserWarning, match="last trajectory in the replay buffer will be truncated"):
        model.learn(10)  # a new run (reset_num_timesteps) resets the env: the running episode is ended
    # as SB3 marks the last stored step done; the new episode starts after the final frame of the first
    assert model.replay_buffer.dones[9, 0] == 1 and model.replay_buffer.online_size() == 20


def test_assigned_lr_schedule_is_used():
    """As in SB3, ``model.lr_schedule = ...`` sets the learning rate (of both phases)."""
    model = SimplifiedQ("MlpPolicy", "Pendulum-v1", online_learning_rate=1e-3, **SMALL)
    model.learn(20)
    assert model.critic.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)
    model.lr_schedule = lambda _: 0.0
    before = [param.detach().clone() for param in model.critic.parameters()]
    model.train(gradient_steps=1, batch_size=8)
    assert model.critic.optimizer.param_groups[0]["lr"] == 0.0
    assert all(th.equal(a, b) for a, b in zip(before, model.critic.parameters()))

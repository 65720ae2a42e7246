"""
How ``SimplifiedQ`` is built: its documented defaults, where each constructor argument arrives, the errors on bad
arguments (whole messages), ``_setup_model``'s choices, the ``"auto"`` resolution, the arguments ``learn()`` passes
on, and what ``save`` stores. Small and fast: no test here trains for more than a few steps.
"""

import dataclasses
import re
import warnings
import zipfile

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.type_aliases import TrainFrequencyUnit

from sb3_simplified_q import SimplifiedQ
from sb3_simplified_q.data.buffers import DemoReplayBuffer, DictDemoReplayBuffer
from sb3_simplified_q.data.datasets import DemoDataset
from sb3_simplified_q.simplified_q import policies as policies_module
from sb3_simplified_q.simplified_q import simplified_q as sq_module
from tests.conftest import ChainEnv, DictImageEnv, chain_demos

TINY = dict(policy_kwargs=dict(net_arch=[8]), device="cpu")


def full(message: str) -> str:
    """A pattern that matches exactly ``message`` (``pytest.raises`` searches, so a changed message still matches)."""
    return f"^{re.escape(message)}$"


def test_defaults_are_the_documented_ones():
    env = ChainEnv(n_states=3, action_dim=2)
    model = SimplifiedQ("MlpPolicy", env, **TINY)
    assert (model.learning_rate, model.buffer_size, model.learning_starts, model.batch_size) == (3e-4, 1_000_000, 0, 512)
    assert (model.tau, model.gamma, model.gradient_steps) == (0.005, 0.99, -1)
    assert (model.train_freq.frequency, model.train_freq.unit) == (1, TrainFrequencyUnit.EPISODE)
    assert model.action_noise is None and model.replay_buffer_class is DemoReplayBuffer
    assert model.optimize_memory_usage is False
    # (the buffer keeps the returns to go with ``return_floor="auto"``: demos may come later; the floor is off without)
    assert model.replay_buffer_kwargs == {"n_steps": 1, "gamma": 0.99, "return_floor": True}
    assert model.return_floor_setting == "auto" and model.return_floor is False and model.replay_buffer.return_floor
    # ``"auto"`` without demos: SAC's online settings
    assert (model.n_steps_setting, model.cql_alpha_setting, model.ntk_coef_setting) == ("auto", "auto", "auto")
    assert (model.cql_mode_setting, model.actor_bc_coef_setting, model.ent_coef_setting) == ("auto", "auto", "auto")
    assert (model.n_steps, model.cql_alpha, model.ntk_coef, model.replay_buffer.n_steps) == (1, 0.0, 0.0, 1)
    assert model.use_target_network_setting == "auto" and model.use_target_network is True
    assert model.critic_target is not None and model.policy_kwargs["use_target_network"] is True
    # ``ent_coef="auto"`` starts at 1, ``target_entropy="auto"`` is minus the action dimension
    assert model.ent_coef == "auto" and model.log_ent_coef.item() == 0.0 and model.target_entropy == -2.0
    assert model.ent_coef_optimizer.param_groups[0]["lr"] == 3e-4
    assert (model.cql_mode, model.cql_n_actions, model.cql_target_gap, model.cql_weight_lr) == ("margin", 1, None, 1e-3)
    assert model.cql_margin == 0.5 and model.actor_bc_scale == "grad"
    assert model.log_cql_weight is None and model.cql_weight_optimizer is None
    assert (model.ntk_mode, model.dr3_coef, model.target_update_interval) == ("gram", 0.0, 1)
    assert model.deterministic_backup is True and model.actor_bc_coef == 0.0
    # with demonstrations "auto" gives the margin penalty, the BC term (1.0, scaled by the critic's slope), a fixed
    # entropy coefficient of 0.01 (no optimiser), the paper's CQL, NTK and 3-step settings and no target critic
    chain = ChainEnv(n_states=3)
    demo = SimplifiedQ("MlpPolicy", chain, demos=chain_demos(chain), **TINY)
    assert (demo.cql_alpha, demo.ntk_coef, demo.n_steps, demo.cql_mode) == (1.0, 0.2, 3, "margin")
    assert (demo.actor_bc_coef, demo.ent_coef, demo.log_ent_coef, demo.ent_coef_optimizer) == (1.0, 0.01, None, None)
    assert demo.ent_coef_tensor.item() == pytest.approx(0.01) and demo.critic_target is None
    # ... and the paper's online learning rate of its frozen-encoder agent, 5e-5 (the offline phase keeps 3e-4)
    assert demo.online_learning_rate == 5e-5 and demo.online_lr_schedule(1.0) == 5e-5 and demo.lr_schedule(1.0) == 3e-4
    # ... and the TD targets raised to the Monte Carlo returns to go (``docs/robomimic.md``)
    assert demo.return_floor is True and demo.replay_buffer.return_floor
    assert (model.demo_paths, model._demo_dataset, model.demo_filter_key, model.demo_key_map) == (None, None, None, None)
    assert (model.offline_gradient_steps, model._offline_steps_done, model.online_learning_rate) == (0, 0, None)
    assert model.online_learning_rate_setting == "auto" and model.online_lr_schedule(1.0) == 3e-4
    assert (model.async_learning, model.async_utd, model.async_max_lag, model.async_publish_interval) == (False, 1.0, None, 60)
    assert (model.use_sde, model.sde_sample_freq, model.use_sde_at_warmup) == (False, -1, False)
    assert (model._stats_window_size, model.tensorboard_log, model.verbose, model.seed) == (100, None, 0, None)
    assert model.replay_buffer.demo_size() == 0 and model.replay_buffer.n_envs == 1
    assert not model.has_demos() and not model._critic_has_modes
    assert model.batch_norm_stats == [] and model.batch_norm_stats_target == []


def test_arguments_reach_the_model(tmp_path):
    env = make_vec_env(lambda: ChainEnv(n_states=3), n_envs=2)
    noise = NormalActionNoise(np.zeros(1), np.ones(1))
    model = SimplifiedQ(
        "MlpPolicy",
        env,
        learning_rate=1e-3,
        buffer_size=77,
        learning_starts=5,
        batch_size=9,
        tau=0.1,
        gamma=0.8,
        train_freq=3,
        gradient_steps=2,
        action_noise=noise,
        replay_buffer_kwargs=dict(demo_ratio=0.25),
        optimize_memory_usage=True,
        n_steps=4,
        ent_coef="auto_0.25",
        target_entropy=-0.5,
        cql_alpha=2.0,
        cql_mode="robomimic",
        cql_n_actions=3,
        cql_target_gap=5.0,
        cql_weight_lr=0.01,
        ntk_coef=0.3,
        ntk_mode="cross",
        dr3_coef=0.01,
        use_target_network=True,
        target_update_interval=2,
        deterministic_backup=False,
        actor_bc_coef=0.4,
        demos=chain_demos(ChainEnv(n_states=3)),
        demo_filter_key="train",
        demo_key_map={"obs": "obs"},
        offline_gradient_steps=7,
        online_learning_rate=5e-5,
        async_learning=True,
        async_utd=0.5,
        async_max_lag=6,
        async_publish_interval=3,
        stats_window_size=7,
        tensorboard_log=str(tmp_path),
        verbose=2,
        seed=3,
        device="cpu",
        policy_kwargs=dict(net_arch=[5]),
    )
    assert (model.learning_rate, model.buffer_size, model.learning_starts, model.batch_size) == (1e-3, 77, 5, 9)
    assert (model.tau, model.gamma, model.gradient_steps) == (0.1, 0.8, 2)
    assert (model.train_freq.frequency, model.train_freq.unit) == (3, TrainFrequencyUnit.STEP)
    assert model.action_noise is noise and model.optimize_memory_usage is True
    assert model.replay_buffer.demo_ratio == 0.25 and model.replay_buffer.n_envs == 2
    assert (model.n_steps, model.replay_buffer.n_steps, model.replay_buffer.gamma) == (4, 4, 0.8)
    assert model.log_ent_coef.item() == pytest.approx(np.log(0.25)) and model.target_entropy == -0.5
    assert (model.cql_alpha, model.cql_mode, model.cql_n_actions, model.cql_target_gap) == (2.0, "robomimic", 3, 5.0)
    assert model.log_cql_weight.item() == 0.0 and model.cql_weight_optimizer.param_groups[0]["lr"] == 0.01
    assert (model.ntk_coef, model.ntk_mode, model.dr3_coef, model.target_update_interval) == (0.3, "cross", 0.01, 2)
    assert model.use_target_network is True and model.critic_target is not None
    assert model.deterministic_backup is False and model.actor_bc_coef == 0.4
    assert model.replay_buffer.demo_size() == 2 and model.has_demos()
    assert (model.demo_filter_key, model.demo_key_map, model.offline_gradient_steps) == ("train", {"obs": "obs"}, 7)
    assert model.online_lr_schedule(1.0) == 5e-5 and model.offline_lr_schedule(1.0) == 1e-3
    assert (model.async_learning, model.async_utd, model.async_max_lag, model.async_publish_interval) == (True, 0.5, 6, 3)
    assert (model._stats_window_size, model.tensorboard_log, model.verbose, model.seed) == (7, str(tmp_path), 2, 3)
    assert model.policy_kwargs["net_arch"] == [5] and model.actor.latent_pi[0].out_features == 5
    # the rest of SB3's arguments
    sde = SimplifiedQ("MlpPolicy", ChainEnv(), use_sde=True, sde_sample_freq=4, use_sde_at_warmup=True, **TINY)
    assert (sde.use_sde, sde.sde_sample_freq, sde.use_sde_at_warmup, sde.actor.use_sde) == (True, 4, True, True)
    float_coef = SimplifiedQ("MlpPolicy", ChainEnv(), ent_coef=0.3, **TINY)
    assert float_coef.ent_coef_tensor.item() == pytest.approx(0.3) and float_coef.ent_coef_optimizer is None
    unset = SimplifiedQ("MlpPolicy", ChainEnv(), _init_setup_model=False, **TINY)
    assert not hasattr(unset, "policy") or unset.policy is None
    assert (unset.cql_alpha_setting, unset.ntk_coef_setting, unset.n_steps_setting) == (None, None, None)
    assert unset.use_target_network_setting is None


def test_in_memory_and_file_demos(tmp_path):
    from sb3_simplified_q.data.datasets import write_robomimic_hdf5

    env = ChainEnv(n_states=3)
    demos = chain_demos(env, n_episodes=2)
    in_memory = SimplifiedQ("MlpPolicy", env, demos=demos, **TINY)
    assert in_memory.demo_paths is None and in_memory._demo_dataset is demos
    path = tmp_path / "demos.hdf5"
    write_robomimic_hdf5(path, demos)
    from_file = SimplifiedQ("MlpPolicy", env, demos=path, **TINY)
    assert from_file.demo_paths == [str(path)] and from_file._demo_dataset is None
    assert from_file.replay_buffer.demo_size() == in_memory.replay_buffer.demo_size() == 4


def test_image_observations_get_the_dict_buffer():
    model = SimplifiedQ("MultiInputPolicy", DictImageEnv(), batch_size=8, buffer_size=50, **TINY)
    assert model.replay_buffer_class is DictDemoReplayBuffer


def test_policy_kwargs_cannot_set_use_target_network():
    with pytest.raises(ValueError, match=full("use_target_network is an algorithm argument: do not set it in policy_kwargs")):
        SimplifiedQ("MlpPolicy", ChainEnv(), policy_kwargs=dict(use_target_network=False))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(n_steps=0), "n_steps must be 'auto' or at least 1, got 0"),
        (dict(n_steps="three"), "n_steps must be 'auto' or at least 1, got 'three'"),
        (
            dict(cql_mode="max"),
            "Unknown cql_mode 'max', expected one of ('weighted', 'margin', 'logsumexp', 'robomimic') or 'auto'",
        ),
        (dict(actor_bc_scale="abs"), "Unknown actor_bc_scale 'abs', expected one of ('q', 'grad')"),
        (dict(ntk_mode="diag"), "Unknown ntk_mode 'diag', expected one of ('gram', 'cross')"),
        (dict(cql_n_actions=0), "cql_n_actions must be at least 1, got 0"),
        (
            dict(cql_target_gap=5.0, cql_alpha=0.0),
            "cql_target_gap needs cql_alpha > 0 (the Lagrange multiplier scales the CQL penalty)",
        ),
        (
            dict(cql_mode="robomimic", use_sde=True),
            "cql_mode='robomimic' samples the squashed Gaussian policy: it does not support use_sde",
        ),
        (dict(actor_bc_coef=-1.0), "Coefficients must be non-negative, got {'actor_bc_coef': -1.0}"),
        (dict(cql_weight_lr=-1.0), "Coefficients must be non-negative, got {'cql_weight_lr': -1.0}"),
        (dict(dr3_coef=-1.0), "Coefficients must be non-negative, got {'dr3_coef': -1.0}"),
        (dict(tau=-0.5), "Coefficients must be non-negative, got {'tau': -0.5}"),
        (dict(cql_alpha=-1.0), "Coefficients must be non-negative, got {'cql_alpha': -1.0}"),
        (dict(cql_alpha=-1.0, ntk_coef=-2.0), "Coefficients must be non-negative, got {'cql_alpha': -1.0, 'ntk_coef': -2.0}"),
        (dict(cql_alpha="on"), "cql_alpha must be a non-negative number or 'auto', got 'on'"),
        (dict(ntk_coef="autox"), "ntk_coef must be a non-negative number or 'auto', got 'autox'"),
        (dict(offline_gradient_steps=-1), "offline_gradient_steps must be non-negative, got -1"),
        (
            dict(online_learning_rate="paper"),
            "online_learning_rate must be a number, a schedule, None or 'auto', got 'paper'",
        ),
        (dict(use_target_network="yes"), "use_target_network must be a bool or 'auto', got 'yes'"),
        (dict(return_floor="on"), "return_floor must be a bool or 'auto', got 'on'"),
        (
            dict(async_learning=True, use_sde=True),
            "async_learning does not support use_sde (the actor's noise would be the learner's)",
        ),
        (dict(async_utd=0.0), "async_utd must be positive, got 0.0"),
        (dict(async_max_lag=-1), "async_max_lag must be non-negative or None, got -1"),
        (dict(async_publish_interval=0), "async_publish_interval must be at least 1, got 0"),
        (dict(ent_coef="auto_0"), "The initial value of ent_coef must be greater than 0, got 0.0"),
        (
            dict(actor_bc_coef=0.5, replay_buffer_class=ReplayBuffer),
            "actor_bc_coef > 0 needs a replay buffer with a demo store (a DemoReplayBuffer)",
        ),
    ],
)
def test_bad_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=full(message)):
        SimplifiedQ("MlpPolicy", ChainEnv(), **{**TINY, **kwargs})


@pytest.mark.parametrize(
    "kwargs", [dict(n_steps=1), dict(cql_mode="logsumexp"), dict(ntk_mode="cross"), dict(cql_n_actions=1)]
)
def test_limit_values_are_accepted(kwargs):
    """The boundaries of the checks above are valid values (and a gap with ``cql_alpha="auto"`` is allowed)."""
    SimplifiedQ("MlpPolicy", ChainEnv(), **{**TINY, **kwargs})
    SimplifiedQ("MlpPolicy", ChainEnv(), cql_target_gap=1.0, async_max_lag=0, async_publish_interval=1, **TINY)
    SimplifiedQ("MlpPolicy", ChainEnv(), tau=0.0, dr3_coef=0.0, actor_bc_coef=0.0, offline_gradient_steps=0, **TINY)
    SimplifiedQ("MlpPolicy", ChainEnv(), use_target_network=np.bool_(False), **TINY)


def test_resolve_auto_and_checks_by_hand():
    names = ("cql_alpha", "ntk_coef", "n_steps", "cql_mode", "actor_bc_coef", "ent_coef")

    def resolve(*values, has_demos):
        return tuple(sq_module._resolve_auto(dict(zip(names, values)), has_demos=has_demos).values())

    auto = ("auto",) * 6
    assert resolve(*auto, has_demos=True) == (1.0, 0.2, 3, "margin", 1.0, 0.01)
    assert resolve(*auto, has_demos=False) == (0.0, 0.0, 1, "margin", 0.0, "auto")
    # the online learning rate: 5e-5 with demos, learning_rate (None) without; a number or a schedule is kept
    schedule = lambda progress: 1e-4 * progress  # noqa: E731
    for given, with_demos, without in (("auto", 5e-5, None), (1e-3, 1e-3, 1e-3), (schedule, schedule, schedule)):
        assert sq_module._resolve_auto({"online_learning_rate": given}, has_demos=True) == {"online_learning_rate": with_demos}
        assert sq_module._resolve_auto({"online_learning_rate": given}, has_demos=False) == {"online_learning_rate": without}
    values = resolve(2, 0.5, 4, "weighted", 1, "auto_0.1", has_demos=True)
    assert values == (2.0, 0.5, 4, "weighted", 1.0, "auto_0.1")
    assert [type(v) for v in values] == [float, float, int, str, float, str]
    assert resolve("auto", 0.5, "auto", "logsumexp", "auto", 0.2, has_demos=True) == (1.0, 0.5, 3, "logsumexp", 1.0, 0.2)
    assert resolve(0.5, "auto", 2, "auto", 0.4, "auto", has_demos=False) == (0.5, 0.0, 2, "margin", 0.4, "auto")
    # the Monte Carlo floor: on with demos, off without; a bool is kept
    for given, with_demos, without in (("auto", True, False), (True, True, True), (False, False, False)):
        assert sq_module._resolve_auto({"return_floor": given}, has_demos=True) == {"return_floor": with_demos}
        assert sq_module._resolve_auto({"return_floor": given}, has_demos=False) == {"return_floor": without}
    sq_module._check_auto(a="auto", b=0.0, c=1)  # no error
    sq_module._check_coefficients(a=0.0, b=2.0)  # no error
    with pytest.raises(ValueError, match=full("Coefficients must be non-negative, got {'b': -0.1}")):
        sq_module._check_auto(a="auto", b=-0.1)


def test_replay_buffer_arguments(recwarn):
    env = ChainEnv(n_states=3)
    own = SimplifiedQ("MlpPolicy", env, gamma=0.7, n_steps=2, replay_buffer_kwargs=dict(demo_ratio=0.3), **TINY)
    assert own.replay_buffer_kwargs == {"n_steps": 2, "gamma": 0.7, "demo_ratio": 0.3, "return_floor": True}
    assert own._buffer_takes_n_steps
    # an n_steps of the buffer's own is kept, also when demos arrive later and "auto" resolves to 3
    fixed = SimplifiedQ("MlpPolicy", env, replay_buffer_kwargs=dict(n_steps=2), batch_size=4, **TINY)
    assert not fixed._buffer_takes_n_steps and fixed.replay_buffer.n_steps == 2
    fixed.replay_buffer.add_demos(chain_demos(env))
    fixed.learn_offline(1)
    assert fixed.n_steps == 3 and fixed.replay_buffer.n_steps == 2
    # SB3's buffer: nothing added to its arguments, and SB3 gives no warning about n_steps
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3 = SimplifiedQ("MlpPolicy", env, replay_buffer_class=ReplayBuffer, n_steps=3, **TINY)
    assert sb3.replay_buffer_kwargs == {} and type(sb3.replay_buffer) is ReplayBuffer and sb3.n_steps == 3


def test_critic_modes_and_running_statistics():
    env = ChainEnv(n_states=3)
    batch = SimplifiedQ("MlpPolicy", env, use_target_network=True, policy_kwargs=dict(net_arch=[8], critic_norm="batch"))
    names = [name for name, _ in batch.critic.named_buffers() if "ra_" in name]
    assert batch._critic_has_modes and len(batch.batch_norm_stats) == len(names) > 0
    assert len(batch.batch_norm_stats_target) == len(names)
    layer = SimplifiedQ("MlpPolicy", env, policy_kwargs=dict(net_arch=[8], critic_norm="layer"), device="cpu")
    assert not layer._critic_has_modes and layer.batch_norm_stats == []


@pytest.mark.parametrize("layer, tracked", [(th.nn.Dropout, False), (th.nn.BatchNorm1d, False), (th.nn.BatchNorm1d, True)])
def test_a_critic_with_dropout_or_torch_batch_norm_has_modes(layer, tracked, monkeypatch):
    from sb3_simplified_q.simplified_q import policies

    make_trunk = policies.make_feature_trunk

    def with_layer(*args, **kwargs):
        trunk = make_trunk(*args, **kwargs)
        trunk.append(th.nn.Dropout(0.1) if layer is th.nn.Dropout else th.nn.BatchNorm1d(8, track_running_stats=tracked))
        return trunk

    monkeypatch.setattr(policies, "make_feature_trunk", with_layer)
    model = SimplifiedQ("MlpPolicy", ChainEnv(n_states=3), **TINY)
    assert model._critic_has_modes
    # torch's running statistics (mean and variance) are copied to a target critic like batch renormalisation's
    assert len(model.batch_norm_stats) == (2 if tracked else 0)


def test_auto_resolution_reports_and_drops_the_target(capsys):
    env = ChainEnv(n_states=3)
    model = SimplifiedQ("MlpPolicy", env, verbose=1, batch_size=4, **TINY)
    capsys.readouterr()
    model._resolve_auto_coefficients()  # nothing changes: nothing printed
    assert capsys.readouterr().out == ""
    model.replay_buffer.add_demos(chain_demos(env))
    model.learn_offline(1)
    out = capsys.readouterr().out
    line = "SimplifiedQ: cql_alpha=1.0, ntk_coef=0.2, n_steps=3, cql_mode=margin, actor_bc_coef=1.0, ent_coef=0.01, "
    assert line + "online_learning_rate=5e-05, return_floor=True\n" in out
    # the online phase's schedule follows the resolved rate (it was made when the model was set up, without demos)
    assert model.online_lr_schedule(1.0) == 5e-5
    # the learned entropy coefficient of "auto" is dropped for the fixed one of demonstrations
    assert model.ent_coef == 0.01 and model.log_ent_coef is None and model.ent_coef_optimizer is None
    assert "SimplifiedQ: use_target_network=False (demonstrations)\n" in out
    assert model.critic_target is None and model.policy.critic_target is None and model.policy.use_target_network is False
    assert model.use_target_network is False
    assert model.batch_norm_stats_target == [] and model.policy_kwargs["use_target_network"] is False
    assert model.replay_buffer.n_steps == 3
    quiet = SimplifiedQ("MlpPolicy", env, batch_size=4, **TINY)
    quiet.replay_buffer.add_demos(chain_demos(env))
    capsys.readouterr()
    quiet.learn_offline(1)
    assert capsys.readouterr().out == "" and quiet.critic_target is None


def test_has_demos_is_kept_once_seen():
    env = ChainEnv(n_states=3)
    model = SimplifiedQ("MlpPolicy", env, demos=chain_demos(env), **TINY)
    assert model.has_demos()
    model.replay_buffer = None  # as after ``load`` without the buffer
    model._demo_dataset = None
    assert model.has_demos()
    fresh = SimplifiedQ("MlpPolicy", env, **TINY)
    assert fresh.has_demos() is False
    fresh.demo_paths = ["demos.hdf5"]  # configured files count before they are loaded
    assert fresh.has_demos()
    other = SimplifiedQ("MlpPolicy", env, **TINY)
    one = chain_demos(env).episodes[0]
    one = dataclasses.replace(
        one,
        observations={"obs": one.observations["obs"][-1:]},
        next_observations={"obs": one.next_observations["obs"][-1:]},
        actions=one.actions[-1:],
        rewards=one.rewards[-1:],
        dones=one.dones[-1:],
    )
    other.replay_buffer.add_demos(DemoDataset(episodes=[one]))  # a store of one transition
    assert other.replay_buffer.demo_size() == 1 and other.has_demos()


def test_learn_passes_its_arguments_on(monkeypatch):
    """SB3's defaults (``tb_log_name`` the class name), the offline phase's own ``log_interval`` and the logger."""
    calls = []

    def fake_learn(self, **kwargs):
        calls.append(("online", kwargs))
        return self

    def fake_offline(self, gradient_steps, **kwargs):
        calls.append(("offline", dict(gradient_steps=gradient_steps, **kwargs)))
        return self

    def fake_async(self, **kwargs):
        calls.append(("async", kwargs))
        return self

    monkeypatch.setattr(OffPolicyAlgorithm, "learn", fake_learn)
    monkeypatch.setattr(sq_module.OfflinePhaseMixin, "learn_offline", fake_offline)
    monkeypatch.setattr(SimplifiedQ, "_learn_async", fake_async)
    monkeypatch.setattr(SimplifiedQ, "_configure_offline_logger", lambda self, name: calls.append(("logger", name)))
    env = ChainEnv(n_states=3)
    model = SimplifiedQ("MlpPolicy", env, demos=chain_demos(env), offline_gradient_steps=5, **TINY)
    assert model.learn(10) is model
    defaults = dict(callback=None, log_interval=4, tb_log_name="SimplifiedQ", reset_num_timesteps=True, progress_bar=False)
    assert calls == [
        ("logger", "SimplifiedQ"),
        ("offline", dict(gradient_steps=5, callback=None, log_interval=1000, progress_bar=False)),
        ("online", dict(total_timesteps=10, **defaults)),
    ]
    assert model._custom_logger is False  # restored after the phase that shared the offline logger
    calls.clear()
    callback = object()
    model._offline_steps_done = 2
    model.learn(3, callback=callback, log_interval=2, tb_log_name="run", reset_num_timesteps=False, progress_bar=True)
    given = dict(callback=callback, log_interval=2, tb_log_name="run", reset_num_timesteps=False, progress_bar=True)
    assert calls == [
        ("logger", "run"),
        ("offline", dict(gradient_steps=3, callback=callback, log_interval=1000, progress_bar=True)),
        ("online", dict(total_timesteps=3, **given)),
    ]
    calls.clear()
    model._offline_steps_done = 5
    model.learn(3)
    assert [phase for phase, _ in calls] == ["online"]
    calls.clear()
    model.async_learning = True  # the asynchronous mode takes the online phase with the same arguments
    model.learn(3)
    assert calls == [("async", dict(total_timesteps=3, **defaults))]


def test_setup_learn_truncates_only_a_new_run_with_optimize_memory_usage():
    env = ChainEnv(n_states=3, horizon=50, threshold=2.0)  # never reaches the goal: one long episode
    model = SimplifiedQ("MlpPolicy", env, optimize_memory_usage=True, train_freq=1, batch_size=4, **TINY)
    model.learn(4)
    assert model.replay_buffer.dones.sum() == 0 and model.optimize_memory_usage is True
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.learn(2, reset_num_timesteps=False)  # the same run: the episode goes on
    assert model.replay_buffer.dones.sum() == 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(2)
    # one warning, the package's: SB3's own check reads the buffer's pos and full, which stay at 0 and False
    assert [str(w.message) for w in caught if "trajectory" in str(w.message)] == [sq_module.TRUNCATION_WARNING]
    assert model.replay_buffer.pos == 0 and model.replay_buffer.full is False
    assert model.replay_buffer.dones[5, 0] == 1 and model.optimize_memory_usage is True
    assert sq_module.TRUNCATION_WARNING.startswith("The last trajectory in the replay buffer will be truncated, see ")
    plain = SimplifiedQ("MlpPolicy", env, train_freq=1, batch_size=4, **TINY)
    plain.learn(4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plain.learn(2)
    assert plain.replay_buffer.dones.sum() == 0
    one = SimplifiedQ("MlpPolicy", env, optimize_memory_usage=True, train_freq=1, batch_size=4, **TINY)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        one.learn(1)  # nothing stored yet: nothing to truncate
    with pytest.warns(UserWarning, match="last trajectory"):
        one.learn(1)  # one stored transition is an episode to end
    assert one.replay_buffer.dones[0, 0] == 1


@pytest.mark.parametrize("optimize_memory_usage", [False, True])
def test_setup_learn_leaves_sb3_buffers_to_sb3(optimize_memory_usage):
    env = ChainEnv(n_states=3, horizon=50, threshold=2.0)
    model = SimplifiedQ(
        "MlpPolicy",
        env,
        replay_buffer_class=ReplayBuffer,
        replay_buffer_kwargs=dict(handle_timeout_termination=False),
        optimize_memory_usage=optimize_memory_usage,
        train_freq=1,
        batch_size=4,
        buffer_size=100,
        **TINY,
    )
    model.learn(4)
    assert model.replay_buffer.optimize_memory_usage is optimize_memory_usage
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(2)
    truncated = [w for w in caught if "last trajectory" in str(w.message)]
    assert len(truncated) == int(optimize_memory_usage)
    assert model.replay_buffer.dones[3, 0] == int(optimize_memory_usage)  # SB3's own truncation of the last step


def test_setup_learn_passes_sb3_defaults_on(monkeypatch):
    calls = []
    monkeypatch.setattr(OffPolicyAlgorithm, "_setup_learn", lambda self, *args: calls.append(args) or (args[0], None))
    callback = object()
    for buffer_class in (None, ReplayBuffer):
        model = SimplifiedQ("MlpPolicy", ChainEnv(), replay_buffer_class=buffer_class, **TINY)
        model._setup_learn(5)
        model._setup_learn(6, callback, False, "name", True)
    assert calls == [(5, None, True, "run", False), (6, callback, False, "name", True)] * 2


@pytest.mark.parametrize("ent_coef, gap", [("auto", None), (0.2, 1.0), ("auto", 1.0)])
def test_save_stores_the_optimisers_and_variables(ent_coef, gap, tmp_path):
    env = ChainEnv(n_states=3)
    model = SimplifiedQ("MlpPolicy", env, ent_coef=ent_coef, cql_target_gap=gap, cql_alpha=1.0, **TINY)
    state_dicts, variables = model._get_torch_save_params()
    expected_dicts = ["policy", "actor.optimizer", "critic.optimizer"]
    expected_variables = []
    if ent_coef == "auto":
        expected_dicts.append("ent_coef_optimizer")
        expected_variables.append("log_ent_coef")
    else:
        expected_variables.append("ent_coef_tensor")
    if gap is not None:
        expected_dicts.append("cql_weight_optimizer")
        expected_variables.append("log_cql_weight")
    assert state_dicts == expected_dicts and variables == expected_variables
    excluded = model._excluded_save_params()
    for name in ("actor", "critic", "critic_target", "_demo_dataset", "_critic_head_parameters", "_async_runner"):
        assert name in excluded
    assert "policy" in excluded and "replay_buffer" in excluded  # SB3's own
    if gap is not None:
        with th.no_grad():
            model.log_cql_weight.fill_(0.7)
    model.save(tmp_path / "model")
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        names = set(archive.namelist())
    assert {f"{name}.pth" for name in expected_dicts} <= names
    loaded = SimplifiedQ.load(tmp_path / "model", env=env)
    if gap is not None:
        assert loaded.log_cql_weight.item() == pytest.approx(0.7)
        assert loaded.cql_weight_optimizer is not None


def test_bc_builds_its_buffer_loads_file_demos_and_passes_learn_arguments(tmp_path, monkeypatch):
    from sb3_simplified_q import BC
    from sb3_simplified_q.data.datasets import write_robomimic_hdf5

    env = ChainEnv(n_states=3)
    path = tmp_path / "demos.hdf5"
    write_robomimic_hdf5(path, chain_demos(env, n_episodes=2))
    model = BC("MlpPolicy", env, demos=path, batch_size=4, **TINY)
    assert model.demo_paths == [str(path)] and model._demo_dataset is None and model.replay_buffer.demo_size() == 4

    class OwnBuffer(DemoReplayBuffer):
        pass

    own = BC("MlpPolicy", env, replay_buffer_class=OwnBuffer, **TINY)
    assert own.replay_buffer_class is OwnBuffer and type(own.replay_buffer) is OwnBuffer
    assert BC("MultiInputPolicy", DictImageEnv(), buffer_size=10, **TINY).replay_buffer_class is DictDemoReplayBuffer
    # save leaves the in-memory demos out
    in_memory = BC("MlpPolicy", env, demos=chain_demos(env), **TINY)
    assert "_demo_dataset" in in_memory._excluded_save_params()
    in_memory.save(tmp_path / "bc")
    with zipfile.ZipFile(tmp_path / "bc.zip") as archive:
        assert "_demo_dataset" not in archive.read("data").decode()
    # learn(): the logger takes the run name, the offline phase the other arguments (SB3's defaults, BC's log_interval)
    calls = []
    monkeypatch.setattr(BC, "_configure_offline_logger", lambda self, name: calls.append(("logger", name)))
    monkeypatch.setattr(BC, "learn_offline", lambda self, steps, **kwargs: calls.append(("offline", steps, kwargs)) or self)
    assert model.learn(5) is model
    assert calls == [("logger", "BC"), ("offline", 5, dict(callback=None, log_interval=1000, progress_bar=False))]
    calls.clear()
    callback = object()
    model.learn(3, callback=callback, log_interval=2, tb_log_name="run", progress_bar=True)
    assert calls == [("logger", "run"), ("offline", 3, dict(callback=callback, log_interval=2, progress_bar=True))]


def test_learn_offline_takes_positional_arguments():
    from stable_baselines3.common.callbacks import BaseCallback

    class Count(BaseCallback):
        def _on_step(self) -> bool:
            return True

    env = ChainEnv(n_states=3)
    model = SimplifiedQ("MlpPolicy", env, demos=chain_demos(env), batch_size=4, **TINY)
    callback = Count()
    model.learn_offline(3, callback, 1)  # gradient steps, callback, log_interval
    assert callback.n_calls == 3 and model._offline_steps_done == 3
    assert model.logger.name_to_value == {}  # dumped every step (log_interval=1)


def test_ntk_penalties_run_in_the_mixed_precision_dtype(monkeypatch):
    seen = []

    def record(module, name, describe):
        original = getattr(module, name)

        def run(*args, **kwargs):
            seen.append((name, describe(*args)))
            return original(*args, **kwargs)

        monkeypatch.setattr(module, name, run)

    record(sq_module, "ntk_penalty", lambda *args: th.is_autocast_enabled("cpu") and th.get_autocast_dtype("cpu"))
    record(policies_module, "off_diagonal_gram_sums", lambda z: z.dtype)
    env = ChainEnv(n_states=3)
    for mixed_precision in (None, "bf16"):
        for ntk_mode in ("gram", "cross"):
            model = SimplifiedQ(
                "MlpPolicy",
                env,
                demos=chain_demos(env),
                batch_size=4,
                ntk_mode=ntk_mode,
                policy_kwargs=dict(net_arch=[8], mixed_precision=mixed_precision),
                device="cpu",
            )
            model.learn_offline(1)
    # the gram mode: the heads' autograd node takes the Gram sums of the joint forward's features in their dtype
    # (bfloat16 under mixed precision); the cross mode pairs the features under the autocast
    expected = [("off_diagonal_gram_sums", th.float32), ("ntk_penalty", False), ("off_diagonal_gram_sums", th.bfloat16)]
    assert seen == [*expected, ("ntk_penalty", th.bfloat16)]


def test_construction_with_demos_resolves_once(capsys):
    """With ``demos`` the paper's values are known from the start: nothing is re-resolved or dropped at set-up."""
    env = ChainEnv(n_states=3)
    model = SimplifiedQ("MlpPolicy", env, demos=chain_demos(env), verbose=1, **TINY)
    assert "SimplifiedQ:" not in capsys.readouterr().out  # (SB3's own lines: device, Monitor wrapper)
    assert (model.cql_alpha, model.ntk_coef, model.n_steps, model.use_target_network) == (1.0, 0.2, 3, False)


def test_a_loaded_model_keeps_setting_its_buffer_n_steps(tmp_path):
    env = ChainEnv(n_states=3)
    model = SimplifiedQ("MlpPolicy", env, batch_size=4, **TINY)
    model.save(tmp_path / "model")
    loaded = SimplifiedQ.load(tmp_path / "model", env=env)
    assert loaded._buffer_takes_n_steps and loaded.replay_buffer.n_steps == 1
    loaded.replay_buffer.add_demos(chain_demos(env))
    loaded.learn_offline(1)
    assert loaded.n_steps == 3 and loaded.replay_buffer.n_steps == 3
    fixed = SimplifiedQ("MlpPolicy", env, replay_buffer_kwargs=dict(n_steps=2), batch_size=4, **TINY)
    fixed.save(tmp_path / "fixed")
    reloaded = SimplifiedQ.load(tmp_path / "fixed", env=env)
    reloaded.replay_buffer.add_demos(chain_demos(env))
    reloaded.learn_offline(1)
    assert not reloaded._buffer_takes_n_steps and reloaded.replay_buffer.n_steps == 2


def test_entropy_optimiser_starts_at_the_schedule_start():
    model = SimplifiedQ("MlpPolicy", ChainEnv(), learning_rate=lambda progress: 1e-3 * progress, **TINY)
    assert model.ent_coef_optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)


def test_saves_from_before_the_settings_keep_their_numbers(tmp_path):
    """A model whose save has no ``*_setting`` attributes keeps the numbers it was saved with."""
    env = ChainEnv(n_states=3)
    model = SimplifiedQ("MlpPolicy", env, cql_alpha=0.5, ntk_coef=0.1, n_steps=2, batch_size=4, **TINY)
    for name in ("cql_alpha_setting", "ntk_coef_setting", "n_steps_setting", "use_target_network_setting"):
        delattr(model, name)
    # a save from before actor_bc_scale existed: its BC term keeps the mean|Q| scale
    path = str(tmp_path / "old.zip")
    old = SimplifiedQ("MlpPolicy", env, actor_bc_coef=0.4, batch_size=4, **TINY)
    old.save(path, exclude=["actor_bc_scale"])
    loaded = SimplifiedQ.load(path, env=env)
    assert loaded.actor_bc_scale == "q" and loaded.actor_bc_coef == 0.4
    old.save(tmp_path / "new.zip")
    assert SimplifiedQ.load(tmp_path / "new.zip", env=env).actor_bc_scale == "grad"
    model.replay_buffer.add_demos(chain_demos(env))
    model.learn_offline(1)
    assert (model.cql_alpha, model.ntk_coef, model.n_steps) == (0.5, 0.1, 2)
    assert model.critic_target is not None  # no "auto" to drop it
    unresolved = SimplifiedQ("MlpPolicy", env, **TINY)
    unresolved.cql_alpha_setting = unresolved.ntk_coef_setting = unresolved.n_steps_setting = None  # as during load
    unresolved.cql_alpha, unresolved.ntk_coef, unresolved.n_steps = 0.7, 0.3, 4
    unresolved._resolve_auto_coefficients()
    assert (unresolved.cql_alpha, unresolved.ntk_coef, unresolved.n_steps) == (0.7, 0.3, 4)


def test_the_latent_cache_gets_the_policy_encoder():
    from sb3_simplified_q.common.extractors import image_policy_kwargs
    from sb3_simplified_q.data.latent_cache import LatentCacheReplayBuffer

    kwargs = image_policy_kwargs("random", actor_arch=(8,), critic_arch=(8,), channels=(4,), hidden_dim=8, latent_dim=4)
    model = SimplifiedQ(
        "MultiInputPolicy", DictImageEnv(), buffer_size=10, replay_buffer_class=LatentCacheReplayBuffer, policy_kwargs=kwargs
    )
    assert model.replay_buffer.encoder is model.policy.latent_encoder()


def test_presets_show_simplified_q_arguments():
    import inspect

    from sb3_simplified_q import CQL, DR3, SACLN, CrossQCQL

    for preset in (CQL, DR3, SACLN, CrossQCQL):
        assert inspect.signature(preset.__init__) == inspect.signature(SimplifiedQ.__init__)
        assert preset.__init__.__name__ == "__init__" and preset.__init__.__wrapped__ is SimplifiedQ.__init__

"""
The update of ``SimplifiedQ.train()`` on fixed batches, against numbers computed independently here.

The policy is replaced by a deterministic one with a known log-probability and the uniform CQL actions by fixed
ones, so that the critic loss of one gradient step can be rebuilt from the critic's public ``forward`` and
``features`` and differentiated by autograd: the critic's gradient left by ``train()`` must be that gradient. Every
algorithm argument these tests depend on is set explicitly.
"""

import copy
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_simplified_q import BC, SimplifiedQ
from sb3_simplified_q.data.datasets import DemoDataset, Episode
from sb3_simplified_q.simplified_q.policies import EnsembleBatchRenorm
from tests.conftest import ChainEnv, DictImageEnv, chain_demos

OBS_DIM, BATCH, LOG_PROB = 4, 6, -1.3

#: The arguments of the update, all explicit (the tests override some of them)
UPDATE = dict(
    learning_rate=1e-3,
    batch_size=BATCH,
    gamma=0.9,
    n_steps=3,
    tau=0.25,
    ent_coef=0.2,
    cql_alpha=0.0,
    cql_mode="weighted",
    cql_n_actions=1,
    ntk_coef=0.0,
    ntk_mode="gram",
    dr3_coef=0.0,
    use_target_network=False,
    target_update_interval=1,
    deterministic_backup=True,
    learning_starts=0,
    gradient_steps=1,
    train_freq=1,
    offline_gradient_steps=0,
    seed=0,
    device="cpu",
)


def make_model(action_dim: int = 1, **kwargs) -> SimplifiedQ:
    args = {**UPDATE, **kwargs}
    args.setdefault("policy_kwargs", dict(net_arch=[8, 8]))
    model = SimplifiedQ("MlpPolicy", ChainEnv(n_states=OBS_DIM, action_dim=action_dim), **args)
    model.set_logger(_null_logger())
    return model


def _null_logger():
    from stable_baselines3.common.logger import configure

    return configure(None, [""])


def fixed_batch(batch: int = BATCH, seed: int = 0, discount: float = 0.9**3, dones=None, rewards=None, action_dim: int = 1):
    gen = th.Generator().manual_seed(seed)
    obs = th.rand(batch, OBS_DIM, generator=gen)
    next_obs = th.rand(batch, OBS_DIM, generator=gen)
    actions = th.rand(batch, action_dim, generator=gen) * 2 - 1
    rewards = th.rand(batch, 1, generator=gen) if rewards is None else th.as_tensor(rewards).reshape(batch, 1).float()
    dones = th.zeros(batch, 1) if dones is None else th.as_tensor(dones).reshape(batch, 1).float()
    return ReplayBufferSamples(obs, actions, next_obs, dones, rewards, th.full((batch, 1), discount))


def known_log_prob(obs: th.Tensor) -> th.Tensor:
    """The log-probability the tests give the policy's actions: ``LOG_PROB + 0.5 * obs[:, 0]`` (one per state)."""
    return LOG_PROB + 0.5 * obs[:, 0]


def deterministic_policy(model: SimplifiedQ) -> None:
    """The actor's deterministic action with a known log-probability, in place of SAC's sampled action."""

    def action_log_prob(obs):
        actions = model.actor(obs, deterministic=True)
        return actions, known_log_prob(obs).detach()

    model.actor.action_log_prob = action_log_prob


def fixed_uniform(monkeypatch, uniform01: th.Tensor) -> None:
    """``th.rand`` (the CQL proposal's draw) returns ``uniform01``: uniform actions ``2 * uniform01 - 1``."""

    def rand(*shape, **kwargs):
        assert tuple(shape) == tuple(uniform01.shape), shape
        return uniform01.clone()

    monkeypatch.setattr(th, "rand", rand)


def q_values(critic, obs, actions) -> th.Tensor:
    """(n_critics, B) from the critic's public forward."""
    return th.cat(critic(obs, actions), dim=1).T


def expected_critic_loss(model, before, batch, ent_coef):
    """The critic loss of the class docstring, from ``forward``/``features`` and explicit loops."""
    cfg, critic, uniform_actions = model, before["critic"], before["uniform_actions"]
    with th.no_grad():
        next_actions = before["actor"](batch.next_observations, deterministic=True)
        bootstrap = before["critic_target"] if cfg.use_target_network else critic
        next_q = q_values(bootstrap, batch.next_observations, next_actions).min(dim=0).values
        if not cfg.deterministic_backup:
            next_q = next_q - ent_coef * known_log_prob(batch.next_observations)
        target = batch.rewards[:, 0] + (1 - batch.dones[:, 0]) * batch.discounts[:, 0] * next_q
    q_data = q_values(critic, batch.observations, batch.actions)
    n_critics, n = q_data.shape
    td = sum(0.5 * ((q_data[i] - target) ** 2).mean() for i in range(n_critics))
    terms = {"td_loss": td}
    loss = td
    if cfg.cql_alpha > 0:
        cql = 0.0
        for i in range(n_critics):
            q_u = th.stack([q_values(critic, batch.observations, uniform_actions[k])[i] for k in range(len(uniform_actions))])
            if cfg.cql_mode == "weighted":
                weights = 1 - th.exp(-((batch.actions[None] - uniform_actions) ** 2).sum(-1))
                cql = cql + (weights * q_u).mean()
            else:  # log of the importance-sampled integral of exp Q over [-1, 1]^d, minus the data Q
                integral = (th.exp(q_u) * 2.0 ** batch.actions.shape[1]).mean(dim=0)
                cql = cql + (th.log(integral) - q_data[i]).mean()
        terms["cql_loss"] = cql
        loss = loss + cfg.cql_alpha * cql
    phi = critic.features(batch.observations, batch.actions)
    phi_next = critic.features(batch.next_observations, next_actions)
    phi_u = critic.features(batch.observations, uniform_actions[0])
    if cfg.ntk_coef > 0:
        ntk = 0.0
        for i in range(n_critics):
            if cfg.ntk_mode == "gram":
                z = th.cat([phi_next[i], phi_u[i]])
                ntk = ntk + sum((z[r] @ z[c]) ** 2 for r in range(2 * n) for c in range(2 * n) if r != c) / (2 * n) ** 2
            else:
                pairs = [(phi_next[i][r] @ phi_u[i][c]) ** 2 for r in range(n) for c in range(n) if r != c]
                ntk = ntk + sum(pairs) / (n * (n - 1))
        terms["ntk_loss"] = ntk
        loss = loss + cfg.ntk_coef * ntk
    if cfg.dr3_coef > 0:
        dr3 = sum((phi[i] * phi_next[i]).sum(-1).mean() for i in range(n_critics))
        terms["dr3_loss"] = dr3
        loss = loss + cfg.dr3_coef * dr3
    terms["critic_loss"] = loss
    return loss, terms, target


def one_update(model, monkeypatch, batch, n_uniform: int = 1, seed: int = 1) -> dict:
    """
    Run one ``train()`` step on ``batch``.

    :return: The uniform actions used and copies of the critic, the target critic and the actor before the step
    """
    action_dim = batch.actions.shape[1]
    uniform01 = th.rand(n_uniform, batch.actions.shape[0], action_dim, generator=th.Generator().manual_seed(seed))
    before = {
        "uniform_actions": 2 * uniform01 - 1,
        "critic": copy.deepcopy(model.critic),
        "critic_target": copy.deepcopy(model.critic_target),
        "actor": copy.deepcopy(model.actor),
    }
    deterministic_policy(model)
    model._sample = lambda batch_size, offline: batch
    # (a context of its own: undoing the whole monkeypatch would also undo conftest's float32 fixture, and the next
    # model built in the same test would take bf16 on a CPU that has it natively)
    with monkeypatch.context() as patch:
        fixed_uniform(patch, uniform01)
        model.train(gradient_steps=1, batch_size=batch.actions.shape[0])
    return before


def assert_gradient_matches(model, critic_before, expected_loss):
    expected_loss.backward()
    for (name, param), (_, reference) in zip(model.critic.named_parameters(), critic_before.named_parameters()):
        assert reference.grad is not None, name
        assert param.grad is not None, name
        th.testing.assert_close(param.grad, reference.grad, rtol=1e-4, atol=1e-6, msg=name)


CASES = {
    "td": dict(),
    "cql_weighted": dict(cql_alpha=0.7, cql_mode="weighted"),
    "cql_logsumexp_k3": dict(cql_alpha=0.7, cql_mode="logsumexp", cql_n_actions=3),
    "ntk_gram": dict(ntk_coef=0.3, ntk_mode="gram"),
    "ntk_cross": dict(ntk_coef=0.3, ntk_mode="cross"),
    "dr3_target": dict(dr3_coef=0.5, use_target_network=True),
    "ntk_target": dict(ntk_coef=0.3, use_target_network=True),
    "entropy_backup": dict(deterministic_backup=False, ent_coef=0.2),
    "all_terms": dict(cql_alpha=0.5, ntk_coef=0.2, dr3_coef=0.1, deterministic_backup=False, ent_coef=0.3),
}


@pytest.mark.parametrize("case", list(CASES))
def test_critic_gradient_is_the_gradient_of_the_loss(case, monkeypatch):
    """
    Every term reaches the critic's gradient with its coefficient, and the bootstrap has no gradient: a
    full-gradient bootstrap, a detached NTK or DR3 term, a flipped CQL sign or a missing entropy term all change
    the gradient.
    """
    kwargs = CASES[case]
    model = make_model(**kwargs)
    if model.use_target_network:  # a target critic unlike the online one: the bootstrap must use it
        with th.no_grad():
            for param in model.critic_target.parameters():
                param.add_(0.05 * th.randn_like(param))
    batch = fixed_batch(dones=[0, 1, 0, 0, 1, 0])
    before = one_update(model, monkeypatch, batch, n_uniform=kwargs.get("cql_n_actions", 1))
    loss, terms, _ = expected_critic_loss(model, before, batch, kwargs.get("ent_coef", 0.2))
    values = model.logger.name_to_value
    for key, value in terms.items():
        assert values[f"train/{key}"] == pytest.approx(float(value), rel=1e-4, abs=1e-6), key
    for key in {"cql_loss", "ntk_loss", "dr3_loss"} - set(terms):
        assert values[f"train/{key}"] == 0.0, key
    assert_gradient_matches(model, before["critic"], loss)


def test_full_gradient_bootstrap_is_caught(monkeypatch):
    """The reference above tells the semi-gradient from a full gradient on this batch (the test is not vacuous)."""
    model = make_model()
    batch = fixed_batch()
    before = one_update(model, monkeypatch, batch)
    critic_before = before["critic"]
    next_actions = before["actor"](batch.next_observations, deterministic=True)
    next_q = q_values(critic_before, batch.next_observations, next_actions).min(dim=0).values
    target = batch.rewards[:, 0] + batch.discounts[:, 0] * next_q  # with its gradient
    q_data = q_values(critic_before, batch.observations, batch.actions)
    full = sum(0.5 * ((q_data[i] - target) ** 2).mean() for i in range(2))
    full.backward()
    weight = model.critic.trunk[0].weight
    assert not th.allclose(weight.grad, critic_before.trunk[0].weight.grad, rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("ntk_mode", ["gram", "cross"])
def test_ntk_term_changes_the_gradient_by_its_own_gradient(ntk_mode, monkeypatch):
    """grad(ntk_coef=c) - grad(ntk_coef=0) = c * grad(NTK penalty), with the penalty computed by loops."""
    grads = {}
    for coef in (0.0, 0.4):
        model = make_model(ntk_coef=coef, ntk_mode=ntk_mode, seed=3)
        batch = fixed_batch(seed=2)
        before = one_update(model, monkeypatch, batch)
        grads[coef] = [param.grad.clone() for param in model.critic.parameters()]
    critic_before = before["critic"]
    with th.no_grad():
        next_actions = before["actor"](batch.next_observations, deterministic=True)
    phi_next = critic_before.features(batch.next_observations, next_actions)
    phi_u = critic_before.features(batch.observations, before["uniform_actions"][0])
    n = BATCH
    penalty = 0.0
    for i in range(2):
        if ntk_mode == "gram":
            z = th.cat([phi_next[i], phi_u[i]])
            penalty = penalty + sum((z[r] @ z[c]) ** 2 for r in range(2 * n) for c in range(2 * n) if r != c) / (2 * n) ** 2
        else:
            penalty = penalty + sum((phi_next[i][r] @ phi_u[i][c]) ** 2 for r in range(n) for c in range(n) if r != c) / (
                n * (n - 1)
            )
    penalty.backward()
    changed = False
    for with_ntk, without, reference in zip(grads[0.4], grads[0.0], critic_before.parameters()):
        # the heads are after the features: the penalty has no gradient there
        penalty_grad = th.zeros_like(with_ntk) if reference.grad is None else reference.grad
        th.testing.assert_close(with_ntk - without, 0.4 * penalty_grad, rtol=1e-3, atol=1e-6)
        changed |= bool((penalty_grad.abs() > 1e-4).any())
    assert changed


@pytest.mark.parametrize("done", [0.0, 1.0])
@pytest.mark.parametrize("deterministic_backup", [True, False])
@pytest.mark.parametrize("use_target_network", [False, True])
def test_target_of_one_transition(done, deterministic_backup, use_target_network, monkeypatch):
    """
    With one transition in the batch, the gradient of each critic's output bias is ``Q_i(s, a) - y``: the target
    is read back from it. ``y = R + gamma^n (1 - d) (min_i Q_i(s_n, a_n) - [entropy])``; ``y = R`` when ``d = 1``.
    """
    ent_coef, gamma, n_steps = 0.2, 0.9, 3
    model = make_model(
        gamma=gamma,
        n_steps=n_steps,
        deterministic_backup=deterministic_backup,
        use_target_network=use_target_network,
        ent_coef=ent_coef,
        cql_alpha=0.0,
        ntk_coef=0.0,
        dr3_coef=0.0,
    )
    if use_target_network:
        with th.no_grad():
            for head in model.critic_target.heads:
                head.bias.add_(1.0)  # the target critic's Q is the online one's + 1
    batch = fixed_batch(batch=1, discount=gamma**n_steps, dones=[done], rewards=[0.5])
    before = one_update(model, monkeypatch, batch)
    critic_before = before["critic"]
    q_data = q_values(critic_before, batch.observations, batch.actions)[:, 0]
    read_targets = [q_data[i].item() - head.bias.grad.item() for i, head in enumerate(model.critic.heads)]
    assert read_targets[0] == pytest.approx(read_targets[1], abs=1e-5)
    with th.no_grad():
        next_actions = before["actor"](batch.next_observations, deterministic=True)
        next_q = q_values(critic_before, batch.next_observations, next_actions).min().item()
    if use_target_network:
        next_q += 1.0
    if not deterministic_backup:
        next_q -= ent_coef * known_log_prob(batch.next_observations).item()
    expected = 0.5 if done else 0.5 + gamma**n_steps * next_q
    assert read_targets[0] == pytest.approx(expected, abs=1e-5)
    if done:
        assert read_targets[0] == pytest.approx(0.5, abs=1e-6)


def test_discount_comes_from_the_batch(monkeypatch):
    """The buffer's per-transition discount gamma^k is used, not gamma (a 1-step transition has gamma^1)."""
    gamma = 0.9
    targets = {}
    for discount in (gamma, gamma**3):
        model = make_model(gamma=gamma, n_steps=3, cql_alpha=0.0, ntk_coef=0.0, dr3_coef=0.0, deterministic_backup=True)
        batch = fixed_batch(batch=1, discount=discount, rewards=[0.0])
        critic_before = one_update(model, monkeypatch, batch)["critic"]
        q_data = q_values(critic_before, batch.observations, batch.actions)[0, 0].item()
        targets[discount] = q_data - model.critic.heads[0].bias.grad.item()
    # same model and batch but the discount: the targets are in the ratio of the discounts
    assert targets[gamma**3] == pytest.approx(targets[gamma] * gamma**2, rel=1e-4)
    assert abs(targets[gamma]) > 1e-3


def test_discount_defaults_to_gamma_without_batch_discounts(monkeypatch):
    """A batch without ``discounts`` (SB3's own replay buffers) is discounted by gamma."""
    gamma = 0.8
    model = make_model(gamma=gamma, n_steps=1, cql_alpha=0.0, ntk_coef=0.0, dr3_coef=0.0, deterministic_backup=True)
    batch = fixed_batch(batch=1, rewards=[0.25])._replace(discounts=None)
    before = one_update(model, monkeypatch, batch)
    q_data = q_values(before["critic"], batch.observations, batch.actions)[0, 0].item()
    with th.no_grad():
        next_actions = before["actor"](batch.next_observations, deterministic=True)
        next_q = q_values(before["critic"], batch.next_observations, next_actions).min().item()
    assert q_data - model.critic.heads[0].bias.grad.item() == pytest.approx(0.25 + gamma * next_q, abs=1e-5)


def test_actor_gradient_and_learned_entropy_coefficient(monkeypatch):
    """
    Actor loss ``mean(alpha log pi - min_i Q_i(s, pi(s)))`` with the critic after its step; with ``ent_coef="auto_0.5"``
    the entropy coefficient of this step is 0.5 and Adam's first step moves ``log alpha`` by ``-lr * sign(grad)``
    where ``grad = -(log pi + target_entropy)``.
    """
    lr = 1e-3
    model = make_model(ent_coef="auto_0.5", target_entropy=-1.0, learning_rate=lr, deterministic_backup=False)
    batch = fixed_batch()
    actor_before = one_update(model, monkeypatch, batch)["actor"]
    assert model.logger.name_to_value["train/ent_coef"] == pytest.approx(0.5)
    # log pi + target entropy < 0 for every state: the coefficient decreases
    log_prob = known_log_prob(batch.observations)
    assert (log_prob - 1.0 < 0).all()
    assert model.log_ent_coef.item() == pytest.approx(math.log(0.5) - lr, abs=1e-6)
    expected_ent_loss = -math.log(0.5) * (log_prob - 1.0).mean().item()
    assert model.logger.name_to_value["train/ent_coef_loss"] == pytest.approx(expected_ent_loss, rel=1e-5)
    # the actor's gradient: the critic after its update, at the actor's own action
    actions = actor_before(batch.observations, deterministic=True)
    q_pi = q_values(model.critic, batch.observations, actions).min(dim=0).values
    actor_loss = (0.5 * log_prob - q_pi).mean()
    assert model.logger.name_to_value["train/actor_loss"] == pytest.approx(actor_loss.item(), rel=1e-4)
    actor_loss.backward()
    for (name, param), (_, reference) in zip(model.actor.named_parameters(), actor_before.named_parameters()):
        if reference.grad is not None:
            th.testing.assert_close(param.grad, reference.grad, rtol=1e-4, atol=1e-7, msg=name)
    # the actor's step does not touch the critic's gradient (frozen during the actor's backward pass)
    assert all(param.requires_grad for param in model.critic.parameters())


def test_actor_sees_a_batch_renorm_critic_in_evaluation_mode(monkeypatch):
    """
    With a batch-renormalised critic the actor's loss uses the critic's running statistics (evaluation mode, as CrossQ),
    and the critic is back in training mode after the step; a critic without normalisation is never switched.
    """
    model = make_model(policy_kwargs=dict(net_arch=[8, 8], critic_norm="batch"))
    assert model._critic_has_modes
    batch = fixed_batch()
    actor_before = one_update(model, monkeypatch, batch)["actor"]
    assert model.critic.training
    actions = actor_before(batch.observations, deterministic=True)
    critic = copy.deepcopy(model.critic)
    with th.no_grad():
        critic.set_training_mode(False)
        q_eval = q_values(critic, batch.observations, actions).min(dim=0).values
        critic.set_training_mode(True)
        q_train = q_values(critic, batch.observations, actions).min(dim=0).values
    log_prob = known_log_prob(batch.observations)
    ent_coef = model.logger.name_to_value["train/ent_coef"]
    expected = (ent_coef * log_prob - q_eval).mean().item()
    assert model.logger.name_to_value["train/actor_loss"] == pytest.approx(expected, rel=1e-4)
    assert abs((ent_coef * log_prob - q_train).mean().item() - expected) > 1e-4  # the two modes differ here
    assert not make_model()._critic_has_modes


def robomimic_penalty(critic, batch, proposals, log_mu):
    """``sum_i mean_b [log sum_k exp(Q_i(s_b, a'_kb) - log mu_kb) - Q_i(s_b, a_b)]`` by explicit loops."""
    q_data = q_values(critic, batch.observations, batch.actions)
    q_proposed = [q_values(critic, batch.observations, proposals[k]) for k in range(len(proposals))]
    n_critics, n = q_data.shape
    total = 0.0
    for i in range(n_critics):
        for b in range(n):
            integral = sum(th.exp(q_proposed[k][i, b] - log_mu[k, b]) for k in range(len(proposals)))
            total = total + (th.log(integral) - q_data[i, b]) / n
    return total


@pytest.mark.parametrize("action_dim", [1, 2])
def test_robomimic_cql_with_policy_proposals_and_its_multiplier(action_dim, monkeypatch):
    """
    ``cql_mode="robomimic"``: K uniform actions (``log mu = -d log 2``), K of ``pi(s)`` and K of ``pi(s_n)`` with their
    own log-probabilities, a log-sum-exp without ``-log K``; the Lagrange multiplier (0.5 here) scales the term and
    takes one step from the penalty per critic (the sum over the two critics halved, without gradient).
    """
    alpha, k, weight_lr, ent_coef = 0.7, 2, 1e-3, 0.2
    model = make_model(
        action_dim=action_dim,
        cql_alpha=alpha,
        cql_mode="robomimic",
        cql_n_actions=k,
        cql_target_gap=0.0,
        cql_weight_lr=weight_lr,
        ntk_coef=0.0,
        dr3_coef=0.0,
        ent_coef=ent_coef,
        deterministic_backup=True,
        use_target_network=False,
    )
    with th.no_grad():
        model.log_cql_weight.fill_(math.log(0.5))
    batch = fixed_batch(action_dim=action_dim, dones=[0, 1, 0, 0, 1, 0])
    gen = th.Generator().manual_seed(7)
    policy_actions = th.rand(2 * k, BATCH, action_dim, generator=gen) * 2 - 1
    policy_log_prob = th.rand(2 * k, BATCH, generator=gen) * 3 - 2

    def sample_policy(observations, next_observations):
        assert observations is batch.observations and next_observations is batch.next_observations
        return policy_actions, policy_log_prob

    penalties = []
    update_cql_weight = model._update_cql_weight

    def recording_update(penalty_per_critic):
        penalties.append(penalty_per_critic)
        return update_cql_weight(penalty_per_critic)

    model._sample_policy = sample_policy
    model._update_cql_weight = recording_update
    before = one_update(model, monkeypatch, batch, n_uniform=k)
    proposals = th.cat([before["uniform_actions"], policy_actions])
    log_mu = th.cat([th.full((k, BATCH), -action_dim * math.log(2.0)), policy_log_prob])
    cql = robomimic_penalty(before["critic"], batch, proposals, log_mu)
    td_only = SimpleNamespace(use_target_network=False, deterministic_backup=True, cql_alpha=0.0, ntk_coef=0.0, dr3_coef=0.0)
    td = expected_critic_loss(td_only, before, batch, ent_coef)[0]
    loss = td + 0.5 * alpha * cql
    values = model.logger.name_to_value
    assert values["train/cql_loss"] == pytest.approx(cql.item(), rel=1e-4)
    assert values["train/td_loss"] == pytest.approx(td.item(), rel=1e-4)
    assert values["train/critic_loss"] == pytest.approx(loss.item(), rel=1e-4)
    assert values["train/cql_weight"] == pytest.approx(0.5)
    assert len(penalties) == 1 and not penalties[0].requires_grad
    assert penalties[0].item() == pytest.approx(cql.item() / 2, rel=1e-4)
    # Adam's first step on log(weight): +lr while alpha * penalty per critic is above the gap (0)
    expected_log_weight = math.log(0.5) + math.copysign(weight_lr, alpha * cql.item() / 2)
    assert model.log_cql_weight.item() == pytest.approx(expected_log_weight, abs=1e-6)
    assert_gradient_matches(model, before["critic"], loss)


@pytest.mark.parametrize("scale", ["q", "grad"])
@pytest.mark.parametrize("n_demo", [4, 1, 0])
def test_actor_bc_term_on_a_fixed_batch(n_demo, scale, monkeypatch):
    """
    ``actor_bc_coef``: the actor loss gains ``coef * mean|min_i Q_i(s, pi(s))| (no gradient) * mean_b sum_d (pi(s_b) -
    a_b)**2`` over the first ``last_demo_count`` rows of the batch (the demo rows; none: no term); with
    ``actor_bc_scale="grad"`` the factor is ``mean_b ||d min_i Q_i(s_b, a) / da||`` at ``a = pi(s_b)`` instead.
    """
    coef, ent_coef = 0.4, 0.2
    model = make_model(
        action_dim=2,
        actor_bc_coef=coef,
        actor_bc_scale=scale,
        ent_coef=ent_coef,
        cql_alpha=0.0,
        ntk_coef=0.0,
        dr3_coef=0.0,
        deterministic_backup=True,
        use_target_network=False,
    )
    batch = fixed_batch(action_dim=2)
    model.replay_buffer.last_demo_count = n_demo
    actor_before = one_update(model, monkeypatch, batch)["actor"]
    actions = actor_before(batch.observations, deterministic=True)
    q_pi = q_values(model.critic, batch.observations, actions).min(dim=0).values
    rl_loss = (ent_coef * known_log_prob(batch.observations) - q_pi).mean()
    bc = sum(((actions[b] - batch.actions[b]) ** 2).sum() for b in range(n_demo)) / max(n_demo, 1)
    if scale == "grad":
        probe = actions.detach().requires_grad_(True)
        (slope,) = th.autograd.grad(q_values(model.critic, batch.observations, probe).min(dim=0).values.sum(), probe)
        factor = slope.norm(dim=-1).mean()
        assert abs(factor.item() - q_pi.abs().mean().item()) > 1e-3  # the two scales differ on this batch
    else:
        factor = q_pi.abs().mean()
    actor_loss = rl_loss + coef * factor.detach() * bc
    values = model.logger.name_to_value
    assert values["train/actor_bc_loss"] == pytest.approx(float(bc), rel=1e-5, abs=1e-8)
    assert values["train/actor_loss"] == pytest.approx(actor_loss.item(), rel=1e-4)
    if n_demo:
        assert float(bc) > 0.05 and abs(actor_loss.item() - rl_loss.item()) > 1e-3
    actor_loss.backward()
    for (name, param), (_, reference) in zip(model.actor.named_parameters(), actor_before.named_parameters()):
        if reference.grad is not None:
            th.testing.assert_close(param.grad, reference.grad, rtol=1e-4, atol=1e-7, msg=name)


#: The pieces of the critic's one joint forward pass: (arguments, pieces); a batch-renormalised critic normalises over them
PIECES = {
    "joint_td": (dict(use_target_network=False), ("data", "next")),
    "target_td": (dict(use_target_network=True), ("data",)),
    "target_cql": (dict(use_target_network=True, cql_alpha=0.5), ("data", "uniform")),
    "joint_ntk_robomimic_mode": (dict(ntk_coef=0.3, cql_mode="robomimic"), ("data", "uniform", "next")),
}


@pytest.mark.parametrize("case", list(PIECES))
def test_batch_renorm_critic_normalises_over_the_pieces_it_needs(case, monkeypatch):
    """
    The joint forward holds the data pairs, the uniform actions only for CQL or NTK (the policy's proposals only for
    ``cql_mode="robomimic"`` with CQL) and the next pairs only without target network or for NTK/DR3: with batch
    renormalisation an extra piece changes the data Q-values (logged as ``q_mean``).
    """
    kwargs, pieces = PIECES[case]
    args = dict(cql_alpha=0.0, cql_mode="weighted", ntk_coef=0.0, dr3_coef=0.0, use_target_network=False)
    model = make_model(**{**args, **kwargs}, policy_kwargs=dict(net_arch=[8, 8], critic_norm="batch"))
    batch = fixed_batch()
    before = one_update(model, monkeypatch, batch)
    critic = before["critic"]
    critic.set_training_mode(True)
    with th.no_grad():
        next_actions = before["actor"](batch.next_observations, deterministic=True)
    by_name = {
        "data": (batch.observations, batch.actions),
        "uniform": (batch.observations, before["uniform_actions"][0]),
        "next": (batch.next_observations, next_actions),
    }

    def q_mean(names):
        reference = copy.deepcopy(critic)
        obs = th.cat([by_name[name][0] for name in names])
        actions = th.cat([by_name[name][1] for name in names])
        with th.no_grad():
            return q_values(reference, obs, actions)[:, :BATCH].mean().item()

    expected = q_mean(pieces)
    assert model.logger.name_to_value["train/q_mean"] == pytest.approx(expected, rel=1e-4, abs=1e-6)
    for other in (("data",), ("data", "next"), ("data", "uniform"), ("data", "uniform", "next")):
        if other != pieces:  # not vacuous: the normalisation tells the pieces apart
            assert abs(q_mean(other) - expected) > 1e-4, other


def test_sb3_replay_buffer_without_bc_term(monkeypatch):
    """SB3's own replay buffer (no demo store, no ``last_demo_count``) trains without the actor's BC term."""
    from stable_baselines3.common.buffers import ReplayBuffer

    model = make_model(replay_buffer_class=ReplayBuffer, actor_bc_coef=0.0, n_steps=1, cql_alpha=0.0, ntk_coef=0.0)
    assert not hasattr(model.replay_buffer, "last_demo_count")
    batch = fixed_batch()._replace(discounts=None)
    one_update(model, monkeypatch, batch)
    assert model._n_updates == 1 and "train/actor_bc_loss" not in model.logger.name_to_value


def test_critic_step_is_adams_first_step(monkeypatch):
    """The critic's parameters move by Adam's first step ``-lr * g / (|g| + eps)`` from the gradient of the loss."""
    lr = 1e-3
    model = make_model(learning_rate=lr, cql_alpha=0.5, ntk_coef=0.2)
    batch = fixed_batch()
    critic_before = one_update(model, monkeypatch, batch)["critic"]
    for param, before in zip(model.critic.parameters(), critic_before.parameters()):
        step = -lr * param.grad / (param.grad.abs() + 1e-8)
        th.testing.assert_close(param.data, before.data + step, rtol=1e-4, atol=1e-6)


def test_target_critic_polyak_every_interval(monkeypatch):
    """With ``tau = 0.25`` and ``target_update_interval = 2`` the target moves after updates 1, 3, ... only."""
    tau = 0.25
    model = make_model(use_target_network=True, tau=tau, target_update_interval=2)
    deterministic_policy(model)
    batch = fixed_batch()
    model._sample = lambda batch_size, offline: batch
    assert model._n_updates == 0
    for update in range(4):
        target_before = [param.clone() for param in model.critic_target.parameters()]
        model.train(gradient_steps=1, batch_size=BATCH)
        for target, before, online in zip(model.critic_target.parameters(), target_before, model.critic.parameters()):
            if update % 2 == 0:
                th.testing.assert_close(target.data, (1 - tau) * before + tau * online.data, rtol=1e-5, atol=1e-7)
            else:
                assert th.equal(target.data, before)
    assert model._n_updates == 4
    assert model.logger.name_to_value["train/n_updates"] == 4
    assert model.logger.name_to_excluded["train/n_updates"] == ("tensorboard",)


def test_cql_pushes_far_actions_down_on_zero_reward_demos():
    """
    Offline on zero-reward demos (the demonstrator's action is +1 everywhere), the weighted CQL term lowers Q at the
    far action -1 below the same run without it; near the demo action (weight ~0) the difference is smaller.

    Measured after 100 steps (seeds 0-3): the far drop is 0.52, 0.75, 0.73, 0.63 and the near drop 0.15, 0.26, 0.22,
    0.15 (with the sign flipped, Q at far actions goes up instead).
    """
    env = ChainEnv(n_states=OBS_DIM)
    demos = chain_demos(env, n_episodes=2)
    for episode in demos.episodes:
        episode.rewards[:] = 0.0
    q_far, q_near = {}, {}
    for alpha in (0.0, 1.0):
        model = SimplifiedQ(
            "MlpPolicy",
            env,
            demos=demos,
            **{**UPDATE, "cql_alpha": alpha, "batch_size": 16},
            policy_kwargs=dict(net_arch=[16]),
        )
        model.set_logger(_null_logger())
        model.learn_offline(100, log_interval=0)
        obs = th.as_tensor(np.stack([env.obs(i) for i in range(OBS_DIM - 1)]))
        with th.no_grad():
            q_far[alpha] = q_values(model.critic, obs, -th.ones(OBS_DIM - 1, 1)).mean().item()
            q_near[alpha] = q_values(model.critic, obs, th.ones(OBS_DIM - 1, 1)).mean().item()
    assert q_far[0.0] - q_far[1.0] > 0.3
    assert q_far[0.0] - q_far[1.0] > 1.5 * abs(q_near[0.0] - q_near[1.0])


def _image_demos(n_steps: int) -> DemoDataset:
    ramp = np.broadcast_to((np.arange(64, dtype=np.uint8) * 4)[None, :, None], (64, 64, 3))
    frames = np.repeat(ramp[None], n_steps + 1, 0)
    proprio = np.full((n_steps + 1, 5), 7.0, np.float32)  # the demo marker: online proprio is standard normal
    vacuum = np.zeros((n_steps + 1, 1), np.float32)
    obs = {"image": frames, "proprio": proprio, "vacuum": vacuum}
    episode = Episode(
        observations={key: value[:-1] for key, value in obs.items()},
        next_observations={key: value[1:] for key, value in obs.items()},
        actions=np.zeros((n_steps, 3), np.float32),
        rewards=np.zeros(n_steps, np.float32),
        dones=np.eye(n_steps, dtype=bool)[-1],
    )
    return DemoDataset(episodes=[episode])


@pytest.mark.parametrize("augment", [True, False])
def test_learn_offline_samples_demos_only_and_augments(augment):
    env = DictImageEnv(episode_length=5)
    model = SimplifiedQ(
        "MultiInputPolicy",
        env,
        demos=_image_demos(6),
        replay_buffer_kwargs=dict(augment_offline=augment, augment_online=False, demo_ratio=0.5),
        **{**UPDATE, "batch_size": 32},
        policy_kwargs=dict(net_arch=[8], features_extractor_kwargs=dict(cnn_output_dim=8)),
    )
    model.set_logger(_null_logger())
    # an online store with transitions in it: the offline phase must not sample them
    vec_env = model.get_env()
    obs = vec_env.reset()
    for _ in range(10):
        action = np.array([env.action_space.sample()])
        next_obs, reward, done, infos = vec_env.step(action)
        model.replay_buffer.add(obs, next_obs, action, reward, done, infos)
        obs = next_obs
    assert model.replay_buffer.online_size() == 10
    batches = []
    original = model._sample

    def recording_sample(batch_size, offline):
        batches.append((offline, original(batch_size, offline)))
        return batches[-1][1]

    model._sample = recording_sample
    model.learn_offline(3, log_interval=0)
    assert len(batches) == 3
    # the policy sees channel-first images (SB3's VecTransposeImage): so do the stored demos
    ramp = th.as_tensor(np.ascontiguousarray(_image_demos(1).episodes[0].observations["image"][0].transpose(2, 0, 1)))
    shifted = 0
    for offline, batch in batches:
        assert offline
        assert th.all(batch.observations["proprio"] == 7.0) and th.all(batch.next_observations["proprio"] == 7.0)
        images = batch.observations["image"]
        assert images.shape == (32, 3, 64, 64)
        shifted += sum(not th.equal(image, ramp) for image in images)
    if augment:
        assert shifted > 0.5 * 3 * 32  # a random shift of +-4 pixels leaves the ramp unchanged only at shift 0 (1/9)
    else:
        assert shifted == 0
    # online batches mix both stores
    np.random.seed(0)
    online = model._sample(32, False)
    assert 0 < int((online.observations["proprio"][:, 0] == 7.0).sum()) < 32


def test_self_imitation_through_learn():
    """A successful online episode reaches the demo store through ``learn()``: its frames, actions and rewards."""
    env = ChainEnv(n_states=3, horizon=50)
    model = SimplifiedQ(
        "MlpPolicy",
        env,
        replay_buffer_kwargs=dict(self_imitation=True),
        **{**UPDATE, "learning_starts": 1000},  # no update: only the data path is tested
        policy_kwargs=dict(net_arch=[8]),
    )
    model.set_logger(_null_logger())
    assert model.replay_buffer.demo_size() == 0
    model.learn(200)
    buffer = model.replay_buffer
    assert buffer.n_self_imitated > 0
    demo, online = buffer.demo, buffer.online
    valid = demo.valid[:, 0]
    # every demo transition is an online transition of an episode that reached the goal (reward 1 at its end)
    assert demo.n_transitions == valid.sum() > 0
    assert demo.rewards[valid, 0].sum() == buffer.n_self_imitated
    assert np.all(demo.rewards[valid, 0][demo.terminals[valid, 0]] == 1.0)
    assert demo.terminals[valid, 0].sum() == buffer.n_self_imitated
    online_pairs = {
        (tuple(o), float(a))
        for o, a in zip(online.frames["obs"][online.valid[:, 0], 0], online.actions[online.valid[:, 0], 0, 0])
    }
    demo_pairs = {(tuple(o), float(a)) for o, a in zip(demo.frames["obs"][valid, 0], demo.actions[valid, 0, 0])}
    assert demo_pairs <= online_pairs
    off = ChainEnv(n_states=3, horizon=50)
    model_off = SimplifiedQ(
        "MlpPolicy",
        off,
        replay_buffer_kwargs=dict(self_imitation=False),
        **{**UPDATE, "learning_starts": 1000},
        policy_kwargs=dict(net_arch=[8]),
    )
    model_off.learn(200)
    assert model_off.replay_buffer.demo_size() == 0


def test_bc_learns_an_observation_dependent_action():
    """BC clones ``a = (0.8 x_0, -0.5 x_1)``: a policy that ignores the observation cannot fit it."""
    env = ChainEnv(n_states=2, action_dim=2)
    rng = np.random.default_rng(0)
    obs = rng.uniform(0, 1, size=(65, 2)).astype(np.float32)
    actions = np.stack([0.8 * obs[:-1, 0], -0.5 * obs[:-1, 1]], axis=1)
    episode = Episode(
        observations={"obs": obs[:-1]},
        next_observations={"obs": obs[1:]},
        actions=actions,
        rewards=np.zeros(64, np.float32),
        dones=np.eye(64, dtype=bool)[-1],
    )
    model = BC(
        "MlpPolicy",
        env,
        demos=DemoDataset(episodes=[episode]),
        batch_size=64,
        learning_rate=3e-3,
        seed=0,
        policy_kwargs=dict(net_arch=[64, 64]),
    )
    model.set_logger(_null_logger())
    model.learn(600)
    test_obs = rng.uniform(0, 1, size=(20, 2)).astype(np.float32)
    predicted, _ = model.predict(test_obs, deterministic=True)
    expected = np.stack([0.8 * test_obs[:, 0], -0.5 * test_obs[:, 1]], axis=1)
    np.testing.assert_allclose(predicted, expected, atol=0.05)
    # the best observation-independent policy (the mean action) is far worse
    assert np.abs(expected - expected.mean(axis=0)).max() > 0.3


def test_bc_loss_and_gradient_on_a_fixed_batch():
    """BC's loss is ``mean_b sum_d (pi(s)_d - a_d)**2`` and its gradient is the actor's."""
    env = ChainEnv(n_states=3, action_dim=2)
    model = BC("MlpPolicy", env, batch_size=5, learning_rate=1e-3, seed=0, policy_kwargs=dict(net_arch=[8]))
    model.set_logger(_null_logger())
    gen = th.Generator().manual_seed(0)
    batch = ReplayBufferSamples(
        th.rand(5, 3, generator=gen),
        th.rand(5, 2, generator=gen) * 2 - 1,
        th.zeros(5, 3),
        th.zeros(5, 1),
        th.zeros(5, 1),
        None,
    )
    model._sample = lambda batch_size, offline: batch
    actor_before = copy.deepcopy(model.policy.actor)
    model.train(gradient_steps=1, batch_size=5)
    predicted = actor_before(batch.observations, deterministic=True)
    loss = sum(((predicted[b] - batch.actions[b]) ** 2).sum() for b in range(5)) / 5
    assert model.logger.name_to_value["train/bc_loss"] == pytest.approx(loss.item(), rel=1e-5)
    assert model._n_updates == 1
    loss.backward()
    for (name, param), (_, reference) in zip(model.policy.actor.named_parameters(), actor_before.named_parameters()):
        if reference.grad is not None:
            th.testing.assert_close(param.grad, reference.grad, rtol=1e-4, atol=1e-7, msg=name)
            step = -1e-3 * param.grad / (param.grad.abs() + 1e-8)
            th.testing.assert_close(param.data, reference.data + step, rtol=1e-4, atol=1e-6)


def test_logged_statistics_are_means_over_the_gradient_steps(monkeypatch):
    """``train(2)`` logs the mean of the two steps' statistics, and the diagnostics of the last batch."""
    logs = []
    for _ in range(2):
        model = make_model(cql_alpha=0.5, ntk_coef=0.2, seed=4)
        deterministic_policy(model)
        batch = fixed_batch(seed=5)
        model._sample = lambda batch_size, offline, batch=batch: batch
        logs.append(model)
    two_steps, one_by_one = logs
    th.manual_seed(6)  # the same uniform CQL actions in both runs
    two_steps.train(gradient_steps=2, batch_size=BATCH)
    th.manual_seed(6)
    per_step = []
    for _ in range(2):
        critic_before = copy.deepcopy(one_by_one.critic)
        one_by_one.train(gradient_steps=1, batch_size=BATCH)
        per_step.append(dict(one_by_one.logger.name_to_value))
    for key in ("critic_loss", "td_loss", "cql_loss", "ntk_loss", "actor_loss", "q_mean"):
        expected = (per_step[0][f"train/{key}"] + per_step[1][f"train/{key}"]) / 2
        assert two_steps.logger.name_to_value[f"train/{key}"] == pytest.approx(expected, rel=1e-5), key
    assert per_step[0]["train/critic_loss"] != pytest.approx(per_step[1]["train/critic_loss"], rel=1e-6)
    assert two_steps.logger.name_to_value["train/n_updates"] == 2
    # the diagnostics: the data Q-values and features of the last batch, before its update
    q_data = q_values(critic_before, batch.observations, batch.actions)
    phi = critic_before.features(batch.observations, batch.actions)
    dots = [abs(float(phi[i][r] @ phi[i][c])) for i in range(2) for r in range(BATCH) for c in range(BATCH) if r != c]
    assert per_step[1]["train/q_mean"] == pytest.approx(q_data.mean().item(), rel=1e-5)
    assert per_step[1]["train/q_max"] == pytest.approx(q_data.max().item(), rel=1e-5)
    assert per_step[1]["train/feature_dot_abs_mean"] == pytest.approx(np.mean(dots), rel=1e-5)


def test_no_gradient_step_changes_nothing():
    model = make_model()
    before = copy.deepcopy(model.policy.state_dict())
    model.train(gradient_steps=0, batch_size=BATCH)
    assert model._n_updates == 0
    assert all(th.equal(value, model.policy.state_dict()[key]) for key, value in before.items())
    assert "train/q_max" not in model.logger.name_to_value


@pytest.mark.parametrize("offline", [True, False])
def test_offline_and_online_learning_rates(offline, monkeypatch):
    """The offline phase uses ``learning_rate``, the online phase ``online_learning_rate``, for all three optimisers."""
    model = make_model(learning_rate=1e-3, online_learning_rate=2e-4, ent_coef="auto_0.5", target_entropy=-1.0)
    deterministic_policy(model)
    batch = fixed_batch()
    model._sample = lambda batch_size, offline: batch
    model.train(gradient_steps=1, batch_size=BATCH, offline=offline)
    expected = 1e-3 if offline else 2e-4
    for optimizer in (model.actor.optimizer, model.critic.optimizer, model.ent_coef_optimizer):
        assert optimizer.param_groups[0]["lr"] == pytest.approx(expected)
    assert model.log_ent_coef.item() == pytest.approx(math.log(0.5) - expected, abs=1e-6)


def test_batch_renorm_statistics_with_a_target_critic(monkeypatch):
    """
    A batch-renormalised critic updates its statistics once per step (the actor's pass uses them frozen), and a
    target critic takes them over: it is evaluated with the online critic's running statistics.
    """
    model = make_model(use_target_network=True, tau=0.25, policy_kwargs=dict(net_arch=[8, 8], critic_norm="batch"))
    deterministic_policy(model)
    batch = fixed_batch()
    model._sample = lambda batch_size, offline: batch
    norms = [module.norm for module in model.critic.modules() if isinstance(module, EnsembleBatchRenorm)]
    target_norms = [module.norm for module in model.critic_target.modules() if isinstance(module, EnsembleBatchRenorm)]
    assert len(norms) == 2
    model.train(gradient_steps=2, batch_size=BATCH)
    for norm, target in zip(norms, target_norms):
        assert norm.steps.item() == 2
        assert not th.equal(norm.ra_mean, th.zeros_like(norm.ra_mean))
        th.testing.assert_close(target.ra_mean, norm.ra_mean)
        th.testing.assert_close(target.ra_var, norm.ra_var)


@pytest.mark.parametrize("floor_offset", [None, -1.0, 1.0])
def test_return_floor_raises_the_target_to_the_return_to_go(floor_offset, monkeypatch):
    """
    With ``return_floor=True`` the target is ``max(R + gamma^n Q(s_n, a_n), G)``, ``G`` the buffer's return to go of the
    transition (-inf: unknown, the target is the TD one); read back from the output bias's gradient as above.
    """
    gamma, n_steps = 0.9, 3
    model = make_model(gamma=gamma, n_steps=n_steps, cql_alpha=0.0, ntk_coef=0.0, dr3_coef=0.0, return_floor=True)
    assert model.replay_buffer.return_floor
    batch = fixed_batch(batch=1, discount=gamma**n_steps, rewards=[0.5])
    with th.no_grad():
        next_actions = model.actor(batch.next_observations, deterministic=True)
        td_target = 0.5 + gamma**n_steps * q_values(model.critic, batch.next_observations, next_actions).min().item()
    floor = -np.inf if floor_offset is None else td_target + floor_offset
    model.replay_buffer.last_return_floor = np.array([floor], np.float32)
    critic_before = one_update(model, monkeypatch, batch)["critic"]
    q_data = q_values(critic_before, batch.observations, batch.actions)[0, 0].item()
    target = q_data - model.critic.heads[0].bias.grad.item()
    assert target == pytest.approx(max(td_target, floor), abs=1e-5)
    assert model.logger.name_to_value["train/return_floor_raised"] == (1.0 if floor_offset == 1.0 else 0.0)


def test_return_floor_needs_a_demo_replay_buffer():
    from stable_baselines3.common.buffers import ReplayBuffer

    with pytest.raises(ValueError, match="return_floor=True needs a DemoReplayBuffer"):
        make_model(return_floor=True, replay_buffer_class=ReplayBuffer)


def test_return_floor_auto_follows_the_demos_and_the_buffer():
    """
    ``return_floor="auto"``: on once there are demos (also demos added to the buffer after the model was built, as
    ``use_target_network="auto"``), off without them, off without complaint where the buffer keeps no returns to go
    (another buffer class, rewards normalised by ``VecNormalize``); the buffer then samples without the floor.
    """
    from stable_baselines3.common.buffers import ReplayBuffer
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    model = make_model()
    assert model.return_floor_setting == "auto" and model.return_floor is False
    chain = ChainEnv(n_states=OBS_DIM)
    model.replay_buffer.add_demos(chain_demos(chain))
    model.learn(total_timesteps=1)
    assert model.return_floor is True and model.replay_buffer.return_floor
    assert "train/return_floor_raised" in model.logger.name_to_value
    plain = make_model(replay_buffer_class=ReplayBuffer, actor_bc_coef=0.0)
    assert plain.return_floor is False and "return_floor" not in plain.replay_buffer_kwargs
    normalised = VecNormalize(DummyVecEnv([lambda: ChainEnv(n_states=OBS_DIM)]), norm_obs=False, norm_reward=True)
    model = SimplifiedQ("MlpPolicy", normalised, demos=chain_demos(chain), **UPDATE, policy_kwargs=dict(net_arch=[8, 8]))
    assert model.return_floor is False and not model.replay_buffer.return_floor
    model.learn(total_timesteps=1)  # samples from the demo store with normalised rewards: no floor, no error
    assert model.replay_buffer.last_return_floor is None and model.return_floor is False

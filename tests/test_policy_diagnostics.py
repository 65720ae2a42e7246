"""policy_diagnostics against values computed by hand on a critic with a known action gradient."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch as th
from torch import nn

from sb3_simplified_q.common.diagnostics import policy_diagnostics


class FixedActor(nn.Module):
    """Deterministic action: the observation's first two entries."""

    def forward(self, obs: th.Tensor, deterministic: bool = True) -> th.Tensor:
        return obs[:, :2]


class QuadraticCritic(nn.Module):
    """Two critics ``Q_i(s, a) = -||a - c_i(s)||^2 + i`` with ``c(s)`` the observation's last two entries."""

    def embed(self, obs: th.Tensor) -> th.Tensor:
        return obs

    def q_and_features(self, embedding: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        centre = embedding[:, 2:]
        q = -((actions - centre) ** 2).sum(dim=-1)
        return th.stack([q, q + 1.0]), th.stack([actions, actions])


def make_model(log_ent_coef: float | None = None, **attributes: object) -> SimpleNamespace:
    model = SimpleNamespace(policy=SimpleNamespace(actor=FixedActor()), critic=QuadraticCritic(), **attributes)
    if log_ent_coef is not None:
        model.log_ent_coef = th.tensor([log_ent_coef])
    return model


def test_policy_diagnostics_by_hand():
    # state k: policy action p_k (first two entries), critic optimum c_k (last two entries)
    obs = th.tensor(
        [
            [0.0, 0.0, 0.5, -0.5],  # optimum up in x, down in y
            [0.2, 0.2, 0.0, 0.6],  # optimum down in x, up in y
            [-0.4, 0.1, -0.1, 0.1],  # up in x, y exactly at the optimum
        ]
    )
    # data actions: agree with the critic's optimum in x for states 0 and 2, disagree for state 1; y toward the data
    # in state 0, away from it in state 1 (data y below the policy while the optimum is above), at it in state 2
    data = th.tensor([[0.9, -0.9], [0.5, 0.0], [0.0, 0.1]])
    model = make_model(log_ent_coef=np.log(0.25), actor_bc_coef=0.5, log_cql_weight=th.tensor([np.log(3.0)]))
    out = policy_diagnostics(model, obs, data, n_uniform=4)
    policy = obs[:, :2]
    np.testing.assert_allclose(out["action_error"], ((policy - data) ** 2).mean(dim=0).numpy(), rtol=1e-6)
    # dQ/da = -2 (p - c): x signs +, -, +; data - p signs in x: +, +, +  -> agree in states 0 and 2: 2/3
    # y: gradient -, +, 0; data - p: -, -, 0 (left out) -> agree in state 0 only: 1/2
    np.testing.assert_allclose(out["grad_alignment"], [2 / 3, 1 / 2])
    grad = -2 * (policy - obs[:, 2:])
    np.testing.assert_allclose(out["grad_magnitude"], grad.abs().mean(dim=0).numpy(), rtol=1e-6)
    # signed means: x gradients +1, -0.4, +0.6; y gradients -1, +0.8, 0
    np.testing.assert_allclose(out["grad_mean"], [(1.0 - 0.4 + 0.6) / 3, (-1.0 + 0.8 + 0.0) / 3], rtol=1e-5)
    # policy and data signs: x (0 vs +), (+ vs +), (- vs 0) -> 1/3; y (0 vs -), (+ vs 0), (+ vs +) -> 1/3
    np.testing.assert_allclose(out["sign_agreement"], [1 / 3, 1 / 3])
    # BC term's gradient on the action: 0.5 * mean|Q(s, pi(s))| * 2 |pi(s) - a|
    q_pi = -((policy - obs[:, 2:]) ** 2).sum(dim=-1)
    expected_bc = 0.5 * q_pi.abs().mean() * 2 * (policy - data).abs().mean(dim=0)
    np.testing.assert_allclose(out["bc_grad_magnitude"], expected_bc.numpy(), rtol=1e-5)
    assert out["cql_weight"] == pytest.approx(3.0)
    # ensemble minimum is the first critic
    assert out["q_data"] == pytest.approx((-((data - obs[:, 2:]) ** 2).sum(dim=-1)).mean().item())
    assert out["q_pi"] == pytest.approx((-((policy - obs[:, 2:]) ** 2).sum(dim=-1)).mean().item())
    # uniform actions in [-1, 1]^2 against optima within [-0.6, 0.6]^2: Q in [-2 * 1.6^2, 0]
    assert -2 * 1.6**2 <= out["q_uniform"] <= 0.0
    assert out["ent_coef"] == pytest.approx(0.25)


class GaussianActor(FixedActor):
    """The same mode, with a pre-tanh Gaussian whose log std is the observation's third entry in x, -1 in y."""

    def get_action_dist_params(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor, dict]:
        log_std = th.stack([obs[:, 2], -th.ones(len(obs))], dim=-1)
        return th.atanh(obs[:, :2].clamp(-0.99, 0.99)), log_std, {}


def test_policy_diagnostics_action_std():
    obs = th.tensor([[0.1, 0.2, 0.0, 0.0], [0.3, -0.2, np.log(3.0), 0.0]])
    model = SimpleNamespace(policy=SimpleNamespace(actor=GaussianActor()))
    out = policy_diagnostics(model, obs, th.zeros(2, 2))
    np.testing.assert_allclose(out["action_std"], [(1.0 + 3.0) / 2, np.exp(-1.0)], rtol=1e-6)
    assert "action_std" not in policy_diagnostics(make_model(), obs, th.zeros(2, 2))  # a deterministic actor: none
    model.policy.actor.use_sde = True  # gSDE's noise is not a per-state std: none
    assert "action_std" not in policy_diagnostics(model, obs, th.zeros(2, 2))


def test_policy_diagnostics_without_critic():
    model = SimpleNamespace(policy=SimpleNamespace(actor=FixedActor()))
    out = policy_diagnostics(model, th.zeros(2, 4), th.ones(2, 2))
    np.testing.assert_allclose(out["action_error"], [1.0, 1.0])
    assert "grad_alignment" not in out and "ent_coef" not in out and "bc_grad_magnitude" not in out
    np.testing.assert_allclose(out["sign_agreement"], [0.0, 0.0])  # sign(0) against sign(1)


def test_training_diagnostics_figure_from_progress_csv(tmp_path):
    from sb3_simplified_q.common.plotting import plot_training_diagnostics, read_progress

    csv = tmp_path / "progress.csv"
    header = "offline/gradient_steps,time/total_timesteps,diag/grad_alignment_0,diag/grad_alignment_1,"
    header += "diag/action_error_0,diag/action_error_1,diag/q_data,diag/q_pi,diag/q_uniform,diag/ent_coef"
    rows = ["250,,0.5,0.6,0.2,0.1,3,2,-1,0.01", "500,,0.4,0.6,0.1,0.1,4,3,-2,0.01", ",60,0.5,0.5,0.1,0.05,5,4,-3,0.02"]
    csv.write_text("\n".join([header, *rows]) + "\n")
    columns = read_progress(str(csv))
    # offline rows at their gradient steps, online rows after the last of them
    assert columns["progress"].tolist() == [250.0, 500.0, 560.0]
    assert np.isnan(columns["time/total_timesteps"][0]) and columns["diag/q_uniform"][2] == -3.0
    path = plot_training_diagnostics(str(csv), str(tmp_path / "diag.png"), ["x", "y"])
    assert (tmp_path / "diag.png").stat().st_size > 10_000 and path.endswith("diag.png")
    csv.write_text("time/total_timesteps,train/q_mean\n60,1.0\n")
    with pytest.raises(ValueError, match="no diag/ entries"):
        plot_training_diagnostics(str(csv), str(tmp_path / "none.png"))

import pytest
import torch as th
from gymnasium import spaces
from sb3_contrib.common.torch_layers import BatchRenorm1d
from stable_baselines3.common.torch_layers import FlattenExtractor

from sb3_simplified_q.simplified_q.policies import (
    EnsembleBatchRenorm,
    EnsembleLayerNorm,
    EnsembleLinear,
    FeatureCritic,
)


def test_ensemble_linear_is_one_linear_per_member():
    th.manual_seed(0)
    layer = EnsembleLinear(3, 5, 4)
    x = th.randn(7, 5)
    out = layer(x)
    assert out.shape == (3, 7, 4)
    for i in range(3):
        assert th.allclose(out[i], x @ layer.weight[i] + layer.bias[i], atol=1e-6)
    per_member = th.randn(3, 7, 5)
    assert th.allclose(layer(per_member)[1], per_member[1] @ layer.weight[1] + layer.bias[1], atol=1e-6)
    # initialised as nn.Linear: uniform in +-1/sqrt(in_features)
    assert layer.weight.abs().max() <= 5**-0.5 and layer.weight.std() > 0.2 * 5**-0.5


def test_ensemble_layer_norm_per_member():
    norm = EnsembleLayerNorm(2, 6)
    with th.no_grad():
        norm.weight.uniform_(0.5, 2.0)
        norm.bias.normal_()
    x = th.randn(2, 4, 6)
    for i in range(2):
        reference = th.nn.LayerNorm(6)
        reference.weight.data, reference.bias.data = norm.weight[i, 0].clone(), norm.bias[i, 0].clone()
        assert th.allclose(norm(x)[i], reference(x[i]), atol=1e-6)


def test_ensemble_batch_renorm_per_member():
    th.manual_seed(0)
    norm = EnsembleBatchRenorm(2, 6, dict(warmup_steps=0))
    references = [BatchRenorm1d(6, warmup_steps=0) for _ in range(2)]
    for _ in range(3):
        x = th.randn(2, 16, 6) * th.tensor([1.0, 5.0]).view(2, 1, 1) + 3.0
        out = norm(x)
        for i in range(2):
            assert th.allclose(out[i], references[i](x[i]), atol=1e-5)
    norm.eval()
    [r.eval() for r in references]
    x = th.randn(2, 5, 6)
    for i in range(2):
        assert th.allclose(norm(x)[i], references[i](x[i]), atol=1e-5)


@pytest.mark.parametrize("norm", [None, "layer", "batch"])
def test_feature_critic_shapes_and_state_dict(norm):
    obs_space = spaces.Box(-1, 1, (4,))
    action_space = spaces.Box(-1, 1, (2,))

    def critic():
        return FeatureCritic(obs_space, action_space, [16, 8], FlattenExtractor(obs_space), 4, n_critics=3, norm=norm)

    a, b = critic(), critic()
    obs, actions = th.randn(10, 4), th.rand(10, 2) * 2 - 1
    q, phi = a.q_and_features(a.embed(obs), actions)
    assert q.shape == (3, 10) and phi.shape == (3, 10, 8) and a.features(obs, actions).shape == (3, 10, 8)
    assert len(a(obs, actions)) == 3 and a(obs, actions)[0].shape == (10, 1)
    b.load_state_dict(a.state_dict())
    a.set_training_mode(False)
    b.set_training_mode(False)
    assert th.equal(a.q_and_features(a.embed(obs), actions)[0], b.q_and_features(b.embed(obs), actions)[0])
    # the members are independent networks
    assert not th.allclose(q[0], q[1])

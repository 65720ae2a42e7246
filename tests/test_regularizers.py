import math

import numpy as np
import pytest
import torch as th

from sb3_simplified_q.common.regularizers import (
    _rows_of_a_larger_block,
    _scaled_gram_gradient,
    add_off_diagonal_gram_gradient,
    behaviour_cloning_loss,
    cql_penalty,
    dr3_penalty,
    feature_dot_abs_mean,
    ntk_gram_penalty,
    ntk_penalty,
    off_diagonal_gram_product,
    off_diagonal_gram_sums,
    uniform_log_density,
)

PHI_A = th.tensor([[1.0, 0.0], [0.0, 1.0]])
PHI_B = th.tensor([[1.0, 1.0], [0.0, 2.0]])


def test_ntk_gram_by_hand():
    # Z = [[1,0],[0,1],[1,1],[0,2]]; (Z Z^T)^2 off the diagonal sums to 20, over 16 entries
    assert ntk_penalty(PHI_A, PHI_B, mode="gram").item() == pytest.approx(20 / 16)


def test_ntk_gram_ignores_the_diagonal():
    # Scaling one row changes only its own squared norm on the diagonal if it is orthogonal to all others
    phi_a = th.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    phi_b = th.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    base = ntk_penalty(phi_a, phi_b, mode="gram")
    phi_b_scaled = th.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 10.0]])
    assert ntk_penalty(phi_a, phi_b_scaled, mode="gram").item() == pytest.approx(base.item())
    # only the pair (a1, b0) overlaps: two symmetric entries of value 1 over 16
    assert base.item() == pytest.approx(2 / 16)


def test_ntk_cross_by_hand():
    # phi_a phi_b^T = [[1, 0], [1, 2]]: squared off-diagonal entries 0 and 1 over 2 pairs
    assert ntk_penalty(PHI_A, PHI_B, mode="cross").item() == pytest.approx(0.5)


@pytest.mark.parametrize("batch, dim", [(5, 3), (3, 8), (4, 4)])  # narrow features, wide features, square
def test_ntk_brute_force_random(batch, dim):
    gen = th.Generator().manual_seed(0)
    phi_a, phi_b = th.randn(batch, dim, generator=gen), th.randn(batch, dim, generator=gen)
    z = th.cat([phi_a, phi_b])
    n = 2 * batch
    gram = sum(float(z[i] @ z[j]) ** 2 for i in range(n) for j in range(n) if i != j) / n**2
    cross = sum(float(phi_a[i] @ phi_b[j]) ** 2 for i in range(batch) for j in range(batch) if i != j) / (batch * (batch - 1))
    assert ntk_penalty(phi_a, phi_b, "gram").item() == pytest.approx(gram, rel=1e-5)
    assert ntk_penalty(phi_a, phi_b, "cross").item() == pytest.approx(cross, rel=1e-5)


@pytest.mark.parametrize("mode", ["gram", "cross"])
def test_ntk_ensemble_is_sum_of_members_and_gradients_reach_features(mode):
    phi_a = th.randn(2, 4, 3, requires_grad=True)
    phi_b = th.randn(2, 4, 3, requires_grad=True)
    total = ntk_penalty(phi_a, phi_b, mode)
    members = sum(ntk_penalty(phi_a[i], phi_b[i], mode) for i in range(2))
    assert total.item() == pytest.approx(members.item(), rel=1e-5)
    total.backward()
    assert phi_a.grad is not None and phi_a.grad.abs().sum() > 0
    assert phi_b.grad is not None and phi_b.grad.abs().sum() > 0


def test_ntk_bad_input():
    with pytest.raises(ValueError, match="ntk_mode"):
        ntk_penalty(PHI_A, PHI_B, mode="nope")
    with pytest.raises(ValueError, match="same shape"):
        ntk_penalty(PHI_A, PHI_B[:1])
    with pytest.raises(ValueError, match=r"^ntk_penalty\(mode='cross'\) needs a batch of at least 2 transitions$"):
        ntk_penalty(PHI_A[:1], PHI_B[:1], mode="cross")


def test_dr3_by_hand():
    # consecutive dot products 1 and 2, unsquared, batch mean
    assert dr3_penalty(PHI_A, PHI_B).item() == pytest.approx(1.5)
    # unsquared: it can be negative (the paper's point against DR3)
    assert dr3_penalty(PHI_A, -PHI_B).item() == pytest.approx(-1.5)
    phi = PHI_A.clone().requires_grad_(True)
    dr3_penalty(phi, PHI_B).backward()
    assert th.allclose(phi.grad, PHI_B / 2)


def test_cql_weighted_by_hand():
    q_sampled = th.tensor([[2.0, -1.0]])  # K=1, B=2
    sampled = th.tensor([[[0.0, 0.0], [1.0, 1.0]]])
    data_actions = th.tensor([[0.0, 0.0], [0.0, 1.0]])
    q_data = th.tensor([5.0, 5.0])
    # weights 1 - exp(-0) = 0 and 1 - exp(-1); q_data does not enter the weighted form
    expected = (0.0 * 2.0 + (1 - math.exp(-1)) * -1.0) / 2
    value = cql_penalty(q_sampled, sampled, q_data, data_actions, mode="weighted")
    assert value.item() == pytest.approx(expected)


def test_cql_margin_by_hand():
    q_sampled = th.tensor([[2.0, -1.0], [4.0, 0.5]])  # K=2, B=2
    sampled = th.tensor([[[0.0, 0.0], [1.0, 1.0]], [[1.0, 0.0], [0.0, 1.0]]])
    data_actions = th.tensor([[0.0, 0.0], [0.0, 1.0]])
    q_data = th.tensor([3.0, 1.0], requires_grad=True)
    q_sampled.requires_grad_(True)
    # weights: state 0: 0 and 1 - e^-1; state 1: 1 - e^-1 and 0; margin 2
    w = 1 - math.exp(-1)
    excess = [2.0 - 3.0 + 0.0, -1.0 - 1.0 + 2 * w, 4.0 - 3.0 + 2 * w, 0.5 - 1.0 + 0.0]  # (k, b) = 00, 01, 10, 11
    expected = sum(max(e, 0.0) for e in excess) / 4
    value = cql_penalty(q_sampled, sampled, q_data, data_actions, mode="margin", margin=2.0)
    assert value.item() == pytest.approx(expected)
    value.backward()
    # only the proposals above their margin get a gradient (1 / (K B)); the data values get none
    assert q_sampled.grad.tolist() == [[0.0, 0.0], [0.25, 0.0]]
    assert q_data.grad is None or q_data.grad.abs().sum() == 0
    # all proposals far below the data action: no penalty, no gradient (the weighted form's gradient never vanishes)
    low = (q_sampled.detach() - 100).requires_grad_(True)
    value = cql_penalty(low, sampled, q_data, data_actions, mode="margin", margin=2.0)
    value.backward()
    assert value.item() == 0.0 and low.grad.abs().sum() == 0
    # a margin per critic broadcasts over (K, B); without a margin the hinge is at the data value
    per_critic = cql_penalty(
        th.stack([q_sampled, q_sampled]).detach(),
        sampled,
        th.stack([q_data, q_data]).detach(),
        data_actions,
        "margin",
        margin=th.tensor([0.0, 2.0])[:, None, None],
    )
    no_margin = cql_penalty(q_sampled.detach(), sampled, q_data.detach(), data_actions, mode="margin")
    assert no_margin.item() == pytest.approx(max(-1.0, 0) / 4 + (4.0 - 3.0) / 4)
    assert per_critic.item() == pytest.approx(no_margin.item() + expected)


def test_cql_logsumexp_by_hand():
    q_sampled = th.tensor([[1.0], [3.0]])  # K=2, B=1
    sampled = th.zeros(2, 1, 2)
    q_data = th.tensor([0.5])
    log_density = uniform_log_density(2)
    assert log_density == pytest.approx(-math.log(4))
    expected = math.log(4) + math.log((math.exp(1) + math.exp(3)) / 2) - 0.5
    value = cql_penalty(q_sampled, sampled, q_data, th.zeros(1, 2), mode="logsumexp", log_density=log_density)
    assert value.item() == pytest.approx(expected)


def test_cql_robomimic_by_hand():
    # K=3 proposals for B=2 states (one uniform, one pi(s), one pi(s')), each with its own log-density, no -log K
    q_sampled = th.tensor([[1.0, 0.0], [2.0, -1.0], [0.5, 4.0]])
    log_density = th.tensor([[-math.log(4), -math.log(4)], [0.3, -0.2], [1.5, 0.1]])
    q_data = th.tensor([0.5, 2.0])
    per_state = [
        math.log(math.exp(1.0 + math.log(4)) + math.exp(2.0 - 0.3) + math.exp(0.5 - 1.5)) - 0.5,
        math.log(math.exp(0.0 + math.log(4)) + math.exp(-1.0 + 0.2) + math.exp(4.0 - 0.1)) - 2.0,
    ]
    value = cql_penalty(q_sampled, th.zeros(3, 2, 2), q_data, th.zeros(2, 2), mode="robomimic", log_density=log_density)
    assert value.item() == pytest.approx(sum(per_state) / 2)
    # the same samples under "logsumexp" differ by exactly log K
    averaged = cql_penalty(q_sampled, th.zeros(3, 2, 2), q_data, th.zeros(2, 2), mode="logsumexp", log_density=log_density)
    assert value.item() - averaged.item() == pytest.approx(math.log(3))


def test_cql_ensemble_and_gradients():
    q_sampled = th.randn(2, 3, 4, requires_grad=True)  # 2 critics, K=3, B=4
    q_data = th.randn(2, 4, requires_grad=True)
    sampled, data_actions = th.rand(3, 4, 2) * 2 - 1, th.rand(4, 2) * 2 - 1
    for mode in ("weighted", "margin", "logsumexp", "robomimic"):
        total = cql_penalty(q_sampled, sampled, q_data, data_actions, mode=mode)
        members = sum(cql_penalty(q_sampled[i], sampled, q_data[i], data_actions, mode=mode) for i in range(2))
        assert total.item() == pytest.approx(members.item(), rel=1e-5)
    cql_penalty(q_sampled, sampled, q_data, data_actions, mode="logsumexp").backward()
    assert q_sampled.grad.abs().sum() > 0 and q_data.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="cql_mode"):
        cql_penalty(q_sampled, sampled, q_data, data_actions, mode="nope")


def test_feature_dot_abs_mean_by_hand():
    # |phi_a phi_b^T| = [[1, 0], [1, 2]]: off-diagonal mean (0 + 1) / 2
    assert feature_dot_abs_mean(PHI_A, PHI_B).item() == pytest.approx(0.5)


def test_feature_dot_abs_mean_of_an_ensemble_and_of_one_row():
    # the mean over critics of each critic's off-diagonal mean |dot|, computed by loops
    phi_a = th.randn(3, 4, 2, generator=th.Generator().manual_seed(0))
    phi_b = th.randn(3, 4, 2, generator=th.Generator().manual_seed(1))
    per_critic = [
        sum(abs(float(phi_a[i, r] @ phi_b[i, c])) for r in range(4) for c in range(4) if r != c) / 12 for i in range(3)
    ]
    assert feature_dot_abs_mean(phi_a, phi_b).item() == pytest.approx(sum(per_critic) / 3, rel=1e-5)
    # one row has no pair: 0, not 0 / 0
    assert feature_dot_abs_mean(PHI_A[:1], PHI_B[:1]).item() == 0.0


@pytest.mark.parametrize("batch, dim", [(4, 3), (3, 5)])  # both ways of computing the off-diagonal sum
@pytest.mark.parametrize("mode", ["gram", "cross"])
def test_ntk_ensemble_by_loops(batch, dim, mode):
    gen = th.Generator().manual_seed(2)
    phi_a, phi_b = th.randn(2, batch, dim, generator=gen), th.randn(2, batch, dim, generator=gen)
    expected = 0.0
    for i in range(2):
        if mode == "gram":
            z, n = th.cat([phi_a[i], phi_b[i]]), 2 * batch
            expected += sum(float(z[r] @ z[c]) ** 2 for r in range(n) for c in range(n) if r != c) / n**2
        else:
            pairs = [float(phi_a[i, r] @ phi_b[i, c]) ** 2 for r in range(batch) for c in range(batch) if r != c]
            expected += sum(pairs) / (batch * (batch - 1))
    assert ntk_penalty(phi_a, phi_b, mode).item() == pytest.approx(expected, rel=1e-5)


def test_dr3_ensemble_by_loops():
    gen = th.Generator().manual_seed(3)
    phi, phi_next = th.randn(2, 5, 3, generator=gen), th.randn(2, 5, 3, generator=gen)
    expected = sum(float(phi[i, b] @ phi_next[i, b]) for i in range(2) for b in range(5)) / 5
    assert dr3_penalty(phi, phi_next).item() == pytest.approx(expected, rel=1e-5)
    with pytest.raises(ValueError, match="same shape"):
        dr3_penalty(phi, phi_next[:, :4])


def test_cql_weighted_by_loops_and_the_defaults():
    """Distances other than 0 and 1 (``||a - a'||**2`` is squared, then negated in the exponent), K=2, two critics."""
    gen = th.Generator().manual_seed(4)
    q_sampled = th.randn(2, 2, 3, generator=gen)  # 2 critics, K=2, B=3
    sampled = th.rand(2, 3, 2, generator=gen) * 2 - 1
    data_actions = th.rand(3, 2, generator=gen) * 2 - 1
    q_data = th.randn(2, 3, generator=gen)
    expected = 0.0
    for i in range(2):
        for k in range(2):
            for b in range(3):
                distance = sum(float(data_actions[b, d] - sampled[k, b, d]) ** 2 for d in range(2))
                expected += (1 - math.exp(-distance)) * float(q_sampled[i, k, b]) / 6
    value = cql_penalty(q_sampled, sampled, q_data, data_actions, mode="weighted")
    assert value.item() == pytest.approx(expected, rel=1e-5)
    # the defaults: the weighted form, and log mu = 0 for the others
    assert cql_penalty(q_sampled, sampled, q_data, data_actions).item() == pytest.approx(expected, rel=1e-5)
    for mode in ("logsumexp", "robomimic"):
        default = cql_penalty(q_sampled, sampled, q_data, data_actions, mode=mode)
        explicit = cql_penalty(q_sampled, sampled, q_data, data_actions, mode=mode, log_density=0.0)
        assert default.item() == pytest.approx(explicit.item(), rel=1e-6)
    # log-sum-exp over the K axis (not the batch axis), per critic, minus the data Q-value
    lse = sum(
        math.log(sum(math.exp(float(q_sampled[i, k, b])) for k in range(2)) / 2) - float(q_data[i, b])
        for i in range(2)
        for b in range(3)
    )
    assert cql_penalty(q_sampled, sampled, q_data, data_actions, mode="logsumexp").item() == pytest.approx(lse / 3, rel=1e-5)


def test_ntk_penalty_default_mode_is_gram():
    assert ntk_penalty(PHI_A, PHI_B).item() == pytest.approx(ntk_penalty(PHI_A, PHI_B, mode="gram").item())


@pytest.mark.parametrize("shape", [(2, 6, 4), (2, 4, 6), (5, 3), (3, 5), (4, 4)])
def test_ntk_gram_penalty_value_and_gradient(shape):
    """The one-product gradient is the true one (``gradcheck``, both computation spaces), the value is the loops'."""
    from sb3_simplified_q.common.regularizers import _SymmetricOffDiagonalSquaredSum

    z = th.randn(*shape, dtype=th.float64, requires_grad=True)
    assert th.autograd.gradcheck(_SymmetricOffDiagonalSquaredSum.apply, (z,))
    rows = z.detach().reshape(-1, *shape[-2:])
    n = shape[-2]
    by_loops = sum(float(r[i] @ r[j]) ** 2 for r in rows for i in range(n) for j in range(n) if i != j) / n**2
    penalty = ntk_gram_penalty(z)
    assert penalty.dtype == th.float64 and penalty.item() == pytest.approx(by_loops, rel=1e-12)
    # the rows' order does not matter, and ntk_penalty's gram mode is this function of the stacked features
    half = n // 2
    assert ntk_gram_penalty(z.flip(-2)).item() == pytest.approx(penalty.item(), rel=1e-12)
    if n % 2 == 0:
        stacked = ntk_penalty(z[..., :half, :], z[..., half:, :], mode="gram")
        assert stacked.item() == pytest.approx(penalty.item(), rel=1e-12)


def test_ntk_gram_penalty_under_bf16_autocast():
    """Products in bfloat16, sums and the gradient in the input's float32: within 1% of float32."""
    z = (th.randn(2, 64, 96) * 0.3).requires_grad_(True)
    exact = ntk_gram_penalty(z)
    (grad_exact,) = th.autograd.grad(exact, z)
    with th.autocast("cpu", dtype=th.bfloat16):
        approx = ntk_gram_penalty(z)
    (grad_approx,) = th.autograd.grad(approx, z)
    assert approx.dtype == th.float32 and grad_approx.dtype == th.float32
    assert approx.item() == pytest.approx(exact.item(), rel=1e-2)
    assert ((grad_approx - grad_exact).norm() / grad_exact.norm()).item() < 2e-2


def _bf16_full_sum(x: th.Tensor, y: th.Tensor) -> float:
    """``||x y^T||_F^2`` from bfloat16 products, in the space the penalties use (``x^T x`` when narrower), in float64."""
    xb, yb = x.bfloat16(), y.bfloat16()
    if x.shape[-1] < x.shape[-2]:
        return float(((xb.transpose(-1, -2) @ xb).double() * (yb.transpose(-1, -2) @ yb).double()).sum())
    return float(((xb @ yb.transpose(-1, -2)).double() ** 2).sum())


@pytest.mark.parametrize("shape", [(2, 40, 24), (2, 24, 40)])
def test_penalties_sum_bf16_products_in_float32(shape):
    """Under bf16 autocast the products are bfloat16 but their squares are summed in float32: a bfloat16 sum is off
    by about 1e-3, these agree with a float64 sum of the same products to 1e-5."""
    from sb3_simplified_q.common.regularizers import _off_diagonal_squared_sum

    x, y = th.randn(*shape), th.randn(*shape)
    with th.autocast("cpu", dtype=th.bfloat16):
        same = _off_diagonal_squared_sum(x, x)
        cross = _off_diagonal_squared_sum(x, y)
        gram = ntk_gram_penalty(x)
    # the diagonal: of the float32 features in the pair form, of the bfloat16-rounded ones in the one-product form
    diagonal_same = float(((x.double() ** 2).sum(-1) ** 2).sum())
    diagonal_cross = float(((x.double() * y.double()).sum(-1) ** 2).sum())
    assert same.dtype == cross.dtype == gram.dtype == th.float32
    assert same.sum().item() == pytest.approx(_bf16_full_sum(x, x) - diagonal_same, rel=1e-5)
    assert cross.sum().item() == pytest.approx(_bf16_full_sum(x, y) - diagonal_cross, rel=1e-5)
    xb = x.bfloat16()
    if shape[-1] < shape[-2]:  # the d x d form: less the diagonal of the bfloat16-rounded features
        expected = _bf16_full_sum(x, x) - float(((xb.double() ** 2).sum(-1) ** 2).sum())
    else:  # the n x n form: the off-diagonal bfloat16 products alone
        products = (xb @ xb.transpose(-1, -2)).double()
        expected = float((products**2).sum() - (products.diagonal(dim1=-2, dim2=-1) ** 2).sum())
    assert gram.item() * shape[-2] ** 2 == pytest.approx(expected, rel=1e-5)


def test_ntk_gram_gradient_under_bf16_autocast_is_the_bf16_products_in_float32():
    z = th.randn(2, 24, 40).requires_grad_(True)
    with th.autocast("cpu", dtype=th.bfloat16):
        penalty = ntk_gram_penalty(z)
    (grad,) = th.autograd.grad(penalty, z)
    zb = z.detach().bfloat16()
    gram = zb @ zb.transpose(-1, -2)
    gram.diagonal(dim1=-2, dim2=-1).zero_()
    expected = 4 * (gram @ zb).double() / 24**2
    assert grad.dtype == th.float32
    # the bfloat16 product, scaled and rounded once more to bfloat16 (relative error at most 2**-8)
    th.testing.assert_close(grad.double(), expected, rtol=2**-8, atol=1e-6)
    # not the gradient with the diagonal left in
    full = 4 * ((zb @ zb.transpose(-1, -2)) @ zb).double() / 24**2
    assert not th.allclose(grad.double(), full, rtol=1e-2)


@pytest.mark.parametrize("shape", [(3, 5, 9), (3, 9, 5)])  # the n x n and the d x d form
def test_symmetric_off_diagonal_sum_per_leading_index(shape):
    """The autograd function of the gram penalty gives one sum per critic, each the brute-force sum of its critic."""
    from sb3_simplified_q.common.regularizers import _SymmetricOffDiagonalSquaredSum

    z = th.randn(*shape, dtype=th.float64)
    found = _SymmetricOffDiagonalSquaredSum.apply(z)
    expected = [
        sum(float(z[c, i] @ z[c, j]) ** 2 for i in range(shape[1]) for j in range(shape[1]) if i != j) for c in range(shape[0])
    ]
    assert found.shape == (shape[0],)
    np.testing.assert_allclose(found.numpy(), expected, rtol=1e-10)


@pytest.mark.parametrize("start", [5, 2], ids=["n-by-n", "d-by-d"])
def test_gram_sums_of_a_view_of_rows_equal_those_of_a_copy(start):
    """
    The rows of the critics' features, as the heads pass them (a strided view): one product per member, no copy, in
    both spaces (7 rows <= 8 columns: ``n x n``; 10 rows > 8 columns: ``d x d``).
    """
    th.manual_seed(0)
    features = th.randn(2, 12, 8, dtype=th.float64)
    view = features[:, start:]
    assert _rows_of_a_larger_block(view) and not _rows_of_a_larger_block(view.contiguous())
    sums, saved = off_diagonal_gram_sums(view)
    sums_copy, saved_copy = off_diagonal_gram_sums(view.contiguous())
    assert len(saved) == (2 if start == 5 else 3)
    th.testing.assert_close(sums, sums_copy)
    for found, expected in zip(saved[1:], saved_copy[1:]):
        th.testing.assert_close(found, expected)
    expected = [((view[i] @ view[i].T).fill_diagonal_(0) ** 2).sum() for i in range(2)]
    th.testing.assert_close(sums, th.stack(expected))
    grad_sums = th.tensor([1.0, -2.0], dtype=th.float64)
    grad = add_off_diagonal_gram_gradient(saved, grad_sums)
    th.testing.assert_close(grad, add_off_diagonal_gram_gradient(saved_copy, grad_sums))
    by_autograd = view.detach().requires_grad_()
    sums_by_hand = th.stack([((z @ z.T).fill_diagonal_(0) ** 2).sum() for z in by_autograd])
    (expected_grad,) = th.autograd.grad((sums_by_hand * grad_sums).sum(), by_autograd)
    th.testing.assert_close(grad, expected_grad)
    th.testing.assert_close(off_diagonal_gram_product(saved) * 4 * grad_sums[:, None, None], expected_grad)
    # the path off the CPU (a tensor scale, no host sync), run here on CPU tensors: new and accumulated into out
    th.testing.assert_close(_scaled_gram_gradient(saved, 4 * grad_sums, None), expected_grad)
    out = th.ones_like(expected_grad)
    assert _scaled_gram_gradient(saved, 4 * grad_sums, out) is out
    th.testing.assert_close(out, expected_grad + 1)
    out = th.ones_like(expected_grad)
    assert add_off_diagonal_gram_gradient(saved, grad_sums, out=out) is out  # (the CPU path into out)
    th.testing.assert_close(out, expected_grad + 1)


def test_behaviour_cloning_loss_by_hand():
    predicted = th.tensor([[0.5, 0.0], [-0.2, 0.4]])
    actions = th.tensor([[1.0, -1.0], [0.0, 0.5]])
    # unclipped: (0.25 + 1) and (0.04 + 0.01), mean 0.65; clipped at 0.9: (0.16 + 0.81) and 0.05, mean 0.51
    assert behaviour_cloning_loss(predicted, actions).item() == pytest.approx(0.65)
    assert behaviour_cloning_loss(predicted, actions, target_clip=0.9).item() == pytest.approx(0.51)
    assert behaviour_cloning_loss(predicted[:0], actions[:0]).item() == 0.0
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="target_clip"):
            behaviour_cloning_loss(predicted, actions, target_clip=bad)
    with pytest.raises(ValueError, match="shape"):
        behaviour_cloning_loss(predicted, actions[:, :1])

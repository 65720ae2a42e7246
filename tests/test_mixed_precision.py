import shutil
from copy import deepcopy

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import configure

from sb3_simplified_q import SimplifiedQ
from sb3_simplified_q.common.optimizers import Bf16CopyAdam
from sb3_simplified_q.common.regularizers import ntk_gram_penalty
from sb3_simplified_q.simplified_q import policies
from sb3_simplified_q.simplified_q.policies import EnsembleLinear, MixedPrecisionSequential, _EnsembleHeads

LOSSES = ("critic_loss", "td_loss", "cql_loss", "ntk_loss", "actor_loss", "q_mean")


def model(mixed_precision, qf=None, policy_kwargs_override=None, **kwargs) -> SimplifiedQ:
    policy_kwargs = dict(net_arch=dict(pi=[64, 64], qf=qf or [256, 256]), mixed_precision=mixed_precision)
    sq = SimplifiedQ(
        "MlpPolicy",
        "Pendulum-v1",
        batch_size=128,
        policy_kwargs={**policy_kwargs, **(policy_kwargs_override or {})},
        seed=0,
        **kwargs,
    )
    sq.set_logger(configure(None, []))
    return sq


def fill(sq: SimplifiedQ, n: int = 400) -> None:
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((n + 1, 3)).astype(np.float32)
    for t in range(n):
        action = rng.uniform(-1, 1, (1, 1)).astype(np.float32)
        done = np.array([t % 50 == 49])
        sq.replay_buffer.add(obs[t : t + 1], obs[t + 1 : t + 2], action, rng.standard_normal(1), done, [{}])


def losses_of_one_step(sq: SimplifiedQ) -> dict[str, float]:
    th.manual_seed(1)
    np.random.seed(1)
    sq.train(gradient_steps=1, batch_size=sq.batch_size)
    return {key: sq.logger.name_to_value[f"train/{key}"] for key in LOSSES}


@pytest.mark.parametrize("kwargs", [{}, {"cql_alpha": 1.0, "ntk_coef": 0.2, "policy_kwargs_qf": [64, 64]}])
def test_bf16_losses_close_to_fp32(kwargs):
    # (the second case: narrow features under a 256-row Gram, the d x d form of the NTK products, in bfloat16)
    kwargs = dict(kwargs)
    qf = kwargs.pop("policy_kwargs_qf", None)
    fp32, bf16 = model(None, qf=qf, **kwargs), model("bf16", qf=qf, **kwargs)
    bf16.policy.load_state_dict(fp32.policy.state_dict())  # the same parameters: only the arithmetic differs
    fill(fp32)
    bf16.replay_buffer = fp32.replay_buffer
    expected, found = losses_of_one_step(fp32), losses_of_one_step(bf16)
    # measured: relative differences below 0.3% (bfloat16 keeps 8 bits of mantissa)
    for key in LOSSES:
        assert found[key] == pytest.approx(expected[key], rel=1e-2, abs=1e-3), key
    assert found != expected  # it did run in lower precision


def test_bf16_runs_the_mlps_in_bf16_with_fp32_state():
    sq = model("bf16")
    fill(sq)
    dtypes = []
    for module in (*sq.critic.trunk, *sq.actor.latent_pi):
        if isinstance(module, (EnsembleLinear, th.nn.Linear)):
            module.register_forward_hook(lambda m, i, out: dtypes.append(out.dtype))
    obs = th.randn(4, 3)
    q, phi = sq.critic.q_and_features(sq.critic.embed(obs), th.zeros(4, 1))
    sq.actor(obs)
    assert set(dtypes) == {th.bfloat16}
    assert q.dtype == th.float32  # the heads and the losses are float32
    assert phi.dtype == th.bfloat16  # the features stay in the trunk's dtype: the Gram products take them as they are
    sq.train(gradient_steps=2, batch_size=32)
    assert all(p.dtype == th.float32 for p in sq.policy.parameters())
    for optimizer in (sq.actor.optimizer, sq.critic.optimizer):
        states = optimizer.state_dict()["state"].values()
        assert states and all(s["exp_avg"].dtype == s["exp_avg_sq"].dtype == th.float32 for s in states)


def test_mixed_precision_saved_and_checked(tmp_path):
    sq = model("bf16")
    sq.save(tmp_path / "bf16")
    assert SimplifiedQ.load(tmp_path / "bf16").policy.mixed_precision == "bf16"
    with pytest.raises(ValueError, match="mixed_precision"):
        model("fp8")


@pytest.mark.parametrize("shared", [True, False])
@pytest.mark.parametrize("in_features", [12, 1100])  # below and above the width of the padded weight gradient
def test_cpu_bf16_ensemble_linear_matches_autocast(shared, in_features):
    """The CPU bf16 path of EnsembleLinear (its own backward) against autograd of the same product under autocast:
    outputs equal, gradients within bfloat16 rounding of each other and far from those of a wrong formula."""
    th.manual_seed(0)
    layer = EnsembleLinear(2, in_features, 24)
    x = th.randn(40, in_features) if shared else th.randn(2, 40, in_features)
    g = th.randn(2, 40, 24)

    def grads(custom: bool) -> tuple[th.Tensor, ...]:
        inputs = x.clone().requires_grad_(True)
        layer.zero_grad()
        with th.autocast("cpu", dtype=th.bfloat16):
            if custom:
                out = layer(inputs)
            else:
                members = inputs.expand(2, -1, -1) if shared else inputs
                out = th.baddbmm(layer.bias, members, layer.weight)
        assert out.dtype == th.bfloat16
        out.backward(g.bfloat16())
        return out.detach(), inputs.grad, layer.weight.grad.clone(), layer.bias.grad.clone()

    found, expected = grads(True), grads(False)
    assert th.equal(found[0], expected[0])
    for a, b in zip(found[1:], expected[1:]):
        assert a.dtype == b.dtype == th.float32
        th.testing.assert_close(a, b, rtol=2e-2, atol=2e-2 * b.abs().max().item())
    # the bias gradient is the batch sum of the output gradient, the weight gradient x^T g
    th.testing.assert_close(found[3], g.bfloat16().float().sum(dim=1, keepdim=True), rtol=1e-2, atol=5e-2)
    members = (x.expand(2, -1, -1) if shared else x).bfloat16().float()
    th.testing.assert_close(found[2], members.mT @ g.bfloat16().float(), rtol=1e-2, atol=5e-2)


def test_keep_freed_memory(monkeypatch):
    import ctypes

    from sb3_simplified_q.common import performance

    assert performance.keep_freed_memory()  # glibc here
    x = th.ones(3000, 3000)  # 36 MB: served from the heap now, not by mmap
    assert float(x.sum()) == 9e6
    assert performance.keep_freed_memory(enabled=False)
    calls = []

    class FakeLibc:
        def mallopt(self, param, value):
            calls.append((param, value))
            return 1

    monkeypatch.setattr(ctypes, "CDLL", lambda name: FakeLibc())
    assert performance.keep_freed_memory(trim_threshold=12345)
    assert calls == [(-4, 0), (-1, 12345)]  # M_MMAP_MAX = 0, M_TRIM_THRESHOLD
    calls.clear()
    assert performance.keep_freed_memory(enabled=False)
    assert calls == [(-4, 65536), (-1, 128 * 1024)]

    def missing(name):
        raise OSError("no C library")

    monkeypatch.setattr(ctypes, "CDLL", missing)
    assert not performance.keep_freed_memory()


def test_adam_is_fused_by_default_and_steps_as_the_default_one():
    sq = model(None)
    for optimizer in (sq.actor.optimizer, sq.critic.optimizer):
        assert optimizer.defaults["fused"] is True
    explicit = model(None, policy_kwargs_override=dict(optimizer_kwargs=dict(foreach=False)))
    assert explicit.critic.optimizer.defaults["fused"] is None  # an explicit choice is kept
    explicit.policy.load_state_dict(sq.policy.state_dict())
    fill(sq)
    explicit.replay_buffer = sq.replay_buffer
    losses_of_one_step(sq)
    losses_of_one_step(explicit)
    for a, b in zip(sq.critic.parameters(), explicit.critic.parameters()):
        th.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("qf", [[1100, 1100], [256, 256]])  # with and without the padded weight gradient
def test_bf16_update_moves_the_critic_as_fp32(qf):
    """One update in bf16 and in fp32 from the same parameters and batch: Adam's first step is lr * sign(gradient), so
    the signs of the parameter changes compare the gradients of the whole update (CQL + NTK + TD). Measured: at least
    99.2% agree per tensor; a wrong gradient would agree on about half."""
    kwargs = dict(cql_alpha=1.0, ntk_coef=0.2)
    fp32, bf16 = model(None, qf=qf, **kwargs), model("bf16", qf=qf, **kwargs)
    bf16.policy.load_state_dict(fp32.policy.state_dict())
    fill(fp32)
    bf16.replay_buffer = fp32.replay_buffer
    before = {key: value.clone() for key, value in fp32.critic.state_dict().items()}
    losses_of_one_step(fp32)
    losses_of_one_step(bf16)
    after_fp32, after_bf16 = fp32.critic.state_dict(), bf16.critic.state_dict()
    for key, start in before.items():
        moved_fp32, moved_bf16 = after_fp32[key] - start, after_bf16[key] - start
        assert moved_fp32.abs().max() > 0, key
        agreement = (th.sign(moved_fp32) == th.sign(moved_bf16)).float().mean().item()
        assert agreement >= 0.98, (key, agreement)


def test_cached_weight_casts_scope():
    from sb3_simplified_q.simplified_q.policies import cached_weight_casts

    th.manual_seed(0)
    layer = EnsembleLinear(2, 6, 5)
    optimizer = th.optim.Adam(layer.parameters(), lr=0.1, fused=True)
    x = th.randn(4, 6)

    def forward() -> th.Tensor:
        with th.autocast("cpu", dtype=th.bfloat16):
            return layer(x)

    outside = forward()
    with cached_weight_casts(layer) as invalidate:
        inside = forward()
        cast = layer._weight_cast[1]
        assert th.equal(inside, outside)
        forward()
        assert layer._weight_cast[1] is cast  # reused
        forward().float().sum().backward()
        optimizer.step()  # fused: the version counter does not move, so the scope must be told
        assert layer._weight_cast[1] is cast
        invalidate()
        stepped = forward()
        assert layer._weight_cast[1] is not cast
        layer.load_state_dict({key: value * 2 for key, value in layer.state_dict().items()})  # seen without being told
        loaded = forward()
    assert not layer._cache_casts and layer._weight_cast is None
    assert th.equal(loaded, forward())
    assert not th.equal(stepped, outside) and not th.equal(loaded, stepped)


@pytest.mark.parametrize("scope", ["no cache", "never invalidated"])
def test_train_with_cached_casts_equals_train_without(monkeypatch, scope):
    """Three bf16 updates with the casts cached give the same parameters, bit for bit, as with a cast per forward pass;
    a scope that never invalidates gives others (the test sees stale casts)."""
    import contextlib

    from sb3_simplified_q.simplified_q import simplified_q as module
    from sb3_simplified_q.simplified_q.policies import cached_weight_casts

    def params_after(sq: SimplifiedQ) -> list[th.Tensor]:
        th.manual_seed(1)
        np.random.seed(1)
        sq.train(gradient_steps=3, batch_size=sq.batch_size)
        return [p.detach().clone() for p in sq.critic.parameters()]

    # (an optimiser other than Adam: Bf16CopyAdam writes the bf16 weights itself, and the casts are not used)
    adamw = dict(optimizer_class=th.optim.AdamW, optimizer_kwargs=dict(weight_decay=0.0))
    reference = model("bf16", policy_kwargs_override=adamw, cql_alpha=1.0, ntk_coef=0.2)
    other = model("bf16", policy_kwargs_override=adamw, cql_alpha=1.0, ntk_coef=0.2)
    other.policy.load_state_dict(reference.policy.state_dict())
    fill(reference)
    other.replay_buffer = reference.replay_buffer
    cached = params_after(reference)

    @contextlib.contextmanager
    def variant(critic):
        if scope == "no cache":
            yield lambda: None
        else:
            with cached_weight_casts(critic):
                yield lambda: None

    monkeypatch.setattr(module, "cached_weight_casts", variant)
    found = params_after(other)
    same = all(th.equal(a, b) for a, b in zip(cached, found))
    assert same if scope == "no cache" else not same


@pytest.mark.parametrize("shared", [True, False])
@pytest.mark.parametrize("width", [24, 1030])  # below and above FUSED_RELU_MIN_WIDTH
@pytest.mark.parametrize("fused_kernel", [True, False])  # oneDNN's fused product, or the fallback of a build without it
def test_cpu_bf16_linear_relu_equals_linear_then_relu(shared, width, fused_kernel, monkeypatch):
    """EnsembleLinear -> ReLU in a MixedPrecisionSequential runs as one product with the ReLU in it: the same output
    bit for bit as the layer then the ReLU, and the same gradients."""
    if fused_kernel and not policies._HAS_FUSED_LINEAR:
        pytest.skip("oneDNN's fused bf16 linear does not run here (not in this build, or no native bf16 on this CPU)")
    monkeypatch.setattr(policies, "_HAS_FUSED_LINEAR", fused_kernel)
    th.manual_seed(0)
    trunk = MixedPrecisionSequential(
        EnsembleLinear(2, 16, width), th.nn.ReLU(), autocast_dtype=th.bfloat16, float_output=False
    )
    x = th.randn(40, 16) if shared else th.randn(2, 40, 16)
    g = th.randn(2, 40, width).bfloat16()

    def run(fuse: bool) -> tuple[th.Tensor, ...]:
        inputs = x.clone().requires_grad_(True)
        trunk.zero_grad()
        with th.autocast("cpu", dtype=th.bfloat16):
            out = trunk(inputs) if fuse else th.relu(trunk[0](inputs))
        out.backward(g)
        return out.detach(), inputs.grad, trunk[0].weight.grad.clone(), trunk[0].bias.grad.clone()

    found, expected = run(True), run(False)
    assert (found[0] == 0).float().mean() > 0.3  # the ReLU is applied
    for a, b in zip(found, expected):
        assert th.equal(a, b)


HAS_COMPILER = any(map(shutil.which, ("g++", "c++")))
needs_compiler = pytest.mark.skipif(not HAS_COMPILER, reason="torch.compile's CPU code needs a C++ compiler")
#: The heads' two paths: a float32 copy of the features, or (bf16 features on CPU) the compiled kernels
HEAD_PATHS = ["copy", pytest.param("compiled", marks=needs_compiler)]


def heads_path(monkeypatch, path: str) -> None:
    """Make the heads take ``path`` whatever the features' size (the tests' features are small)."""
    monkeypatch.setattr(policies, "COMPILED_HEADS_MIN_NUMEL", 1 if path == "compiled" else 2**62)


@pytest.mark.parametrize(
    "dtype, path", [(th.float32, "copy"), (th.bfloat16, "copy"), pytest.param(th.bfloat16, "compiled", marks=needs_compiler)]
)
@pytest.mark.parametrize("rows", [6, 40])  # the n x n and the d x d space of the Gram sums (d = 16)
def test_heads_with_gram_equal_heads_plus_gram_penalty(dtype, path, rows, monkeypatch):
    """The heads' node with the Gram sums of the rows from gram_start on gives the Q-values of the heads, the sums of
    ntk_gram_penalty, and the gradients of both terms as two separate functions."""
    heads_path(monkeypatch, path)
    th.manual_seed(0)
    phis = th.randn(2, 10 + rows, 16).to(dtype).requires_grad_(True)
    weight, bias = th.randn(2, 1, 16), th.randn(2, 1, 1)
    g_q, g_sums = th.randn(2, 10 + rows), th.tensor([0.7, -1.3])

    q, sums, _ = _EnsembleHeads.apply(phis, weight, bias, 10)
    (head_grad,) = th.autograd.grad(q, phis, g_q, retain_graph=True)
    (gram_grad,) = th.autograd.grad(sums, phis, g_sums, retain_graph=True)
    (both,) = th.autograd.grad((q, sums), phis, (g_q, g_sums))

    q_ref, _, _ = _EnsembleHeads.apply(phis, weight, bias, None)
    th.testing.assert_close(q, q_ref, rtol=0, atol=0)
    reference = phis.detach().float().requires_grad_(True)
    per_critic = th.stack([ntk_gram_penalty(reference[i, 10:]) * rows**2 for i in range(2)])
    th.testing.assert_close(sums, per_critic.detach(), rtol=2e-2 if dtype == th.bfloat16 else 1e-5, atol=1e-3)
    (per_critic * g_sums).sum().backward()
    # float32: sums of 16 to 40 products in another order than autograd's (measured up to 1.3e-5 relative on an AVX2
    # CPU, where the default 1.3e-6 fails)
    scale = reference.grad.abs().max().item()
    tolerance = dict(rtol=3e-2, atol=3e-2 * scale) if dtype == th.bfloat16 else dict(rtol=1e-4, atol=1e-5 * scale)
    th.testing.assert_close(gram_grad.float(), reference.grad, **tolerance)
    assert th.all(gram_grad[:, :10] == 0)  # the rows before gram_start get none of it
    # g w^T, rounded to the features' dtype (the compiled kernel multiplies in float32, the copy's product in theirs)
    outer = g_q[..., None] * weight
    rounding = dict(rtol=1e-2, atol=1e-2 * outer.abs().max().item()) if dtype == th.bfloat16 else {}
    th.testing.assert_close(head_grad.float(), outer, **rounding)
    th.testing.assert_close(both.float(), head_grad.float() + gram_grad.float(), **tolerance)


@pytest.mark.parametrize("path", HEAD_PATHS)
@pytest.mark.parametrize("gram_start", [None, 8])
def test_heads_with_relu_mask_and_the_features_own_gradient(path, gram_start, monkeypatch):
    """The features the heads return take their own gradient (a DR3 term, say) into the heads' backward, and with
    relu_mask the mask of the ReLU that made them applies to the sum of all of it: what autograd of relu then the
    heads, the Gram sums and the term gives."""
    heads_path(monkeypatch, path)
    th.manual_seed(0)
    pre = th.randn(2, 20, 16).bfloat16()
    weight, bias = th.randn(2, 1, 16), th.randn(2, 1, 1)
    g_q, g_sums = th.randn(2, 20), th.tensor([0.7, -1.3])

    def grad_of_pre(fused: bool) -> th.Tensor:
        inputs = pre.clone().requires_grad_(True)
        phis = inputs.relu()
        if fused:  # the mask left to the heads: they take the ReLU's output, not its graph
            phis = phis.detach().requires_grad_(True)
        q, sums, features = _EnsembleHeads.apply(phis, weight, bias, gram_start, fused)
        loss = (q * g_q).sum() + (sums * g_sums).sum() + (features.float() ** 2).sum()
        (grad,) = th.autograd.grad(loss, phis)
        return grad if fused else th.autograd.grad(phis, inputs, grad)[0]

    found, expected = grad_of_pre(True), grad_of_pre(False)
    assert th.all(found[pre <= 0] == 0) and (pre <= 0).float().mean() > 0.3  # the mask is applied
    th.testing.assert_close(found.float(), expected.float(), rtol=2e-2, atol=2e-2 * expected.abs().max().item())


@pytest.mark.parametrize("path", HEAD_PATHS)
def test_heads_on_bf16_features_equal_the_float32_product(monkeypatch, path):
    """On CPU the heads on bf16 features give the Q-values and gradients of the float32 product of the same
    (bf16-valued) features."""
    heads_path(monkeypatch, path)
    th.manual_seed(0)
    phis = th.randn(2, 20, 16).bfloat16().requires_grad_(True)
    weight, bias = th.randn(2, 1, 16, requires_grad=True), th.randn(2, 1, 1, requires_grad=True)
    g_q = th.randn(2, 20)
    q, _, _ = _EnsembleHeads.apply(phis, weight, bias, None)
    grads = th.autograd.grad(q, (phis, weight, bias), g_q)
    wide = phis.detach().float().requires_grad_(True)
    weight_ref, bias_ref = weight.detach().clone().requires_grad_(True), bias.detach().clone().requires_grad_(True)
    q_ref = (wide @ weight_ref.mT + bias_ref).squeeze(-1)
    grads_ref = th.autograd.grad(q_ref, (wide, weight_ref, bias_ref), g_q)
    th.testing.assert_close(q, q_ref, rtol=1e-6, atol=1e-6)
    th.testing.assert_close(grads[0].float(), grads_ref[0], rtol=1e-2, atol=1e-2 * grads_ref[0].abs().max().item())
    th.testing.assert_close(grads[1], grads_ref[1], rtol=1e-6, atol=1e-6)
    th.testing.assert_close(grads[2], grads_ref[2], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("n_members", [2, 3])
@pytest.mark.parametrize("dim", [12, 1100])  # below and above PADDED_WEIGHT_GRAD_MIN_WIDTH
def test_weight_and_bias_products(n_members, dim):
    """x^T g and 1^T g of each member, and for twin members of wide inputs a weight gradient in one contiguous block
    (which the parameter's .grad takes without a copy)."""
    th.manual_seed(0)
    x, g = th.randn(n_members, 30, dim).bfloat16(), th.randn(n_members, 30, 9).bfloat16()
    weight, bias = policies._weight_and_bias_products(x, g)
    th.testing.assert_close(weight.float(), x.float().mT @ g.float(), rtol=1e-2, atol=1e-1)
    th.testing.assert_close(bias.float(), g.float().sum(dim=1, keepdim=True), rtol=1e-2, atol=1e-1)
    assert weight.shape == (n_members, dim, 9) and bias.shape == (n_members, 1, 9)
    assert weight.is_contiguous() == (n_members == 2 and dim >= policies.PADDED_WEIGHT_GRAD_MIN_WIDTH)


@pytest.mark.parametrize("path", HEAD_PATHS)
@pytest.mark.parametrize("ntk", [True, False])
def test_critic_gradients_with_the_mask_in_the_heads(path, ntk, monkeypatch):
    """Whether the heads apply the last ReLU's mask (compiled path: the layer leaves it out) or the layer does (copy
    path), the bf16 critic's parameter gradients are those of the same critic written out in float32; a DR3-like term
    on the features the critic returns joins them."""
    heads_path(monkeypatch, path)
    th.manual_seed(0)
    critic = model("bf16", qf=[32, 32]).critic
    embedding, actions = th.randn(24, 3), th.rand(24, 1) * 2 - 1
    gram_start = 8 if ntk else None
    q, phis, sums = critic.q_features_and_gram(embedding, actions, gram_start)
    (q.square().sum() + sums.sum() + phis.float().square().sum() * 0.1).backward()
    found = [p.grad.float() for p in critic.parameters()]

    params = [p.detach().clone().requires_grad_(True) for p in critic.parameters()]
    (w1, b1, w2, b2, hw0, hb0, hw1, hb1) = params  # trunk layers, then the two heads
    h = th.relu(th.relu(th.cat([embedding, actions], dim=1) @ w1 + b1) @ w2 + b2)  # (2, 24, 32)
    q_ref = th.stack([(h[0] @ hw0.T + hb0).squeeze(-1), (h[1] @ hw1.T + hb1).squeeze(-1)])
    loss = q_ref.square().sum() + h.square().sum() * 0.1
    if ntk:
        loss = loss + sum(ntk_gram_penalty(h[i, gram_start:]) * (24 - gram_start) ** 2 for i in range(2))
    loss.backward()
    for a, b in zip(found, (p.grad for p in params)):
        th.testing.assert_close(a, b, rtol=5e-2, atol=5e-2 * b.abs().max().item())


def adam_pair(copy_kwargs: dict | None = None) -> tuple:
    """Two parameters (the first copied, with bf16 gradients) under Bf16CopyAdam, and the same under Adam."""
    th.manual_seed(0)
    values = [th.randn(2, 9, 7), th.randn(2, 1, 7)]
    params = [th.nn.Parameter(v.clone()) for v in values]
    params[0].grad_dtype = None
    reference = [th.nn.Parameter(v.clone()) for v in values]
    kwargs = dict(lr=1e-2, fused=True, **(copy_kwargs or {}))
    return params, Bf16CopyAdam(params, copied=params[:1], **kwargs), reference, th.optim.Adam(reference, **kwargs)


def adam_steps(params, optimizer, reference, reference_optimizer, n_steps: int = 4) -> None:
    for step in range(n_steps):
        grads = [th.randn(2, 9, 7).bfloat16(), th.randn(2, 1, 7)]
        params[0].grad, params[1].grad = grads
        reference[0].grad, reference[1].grad = grads[0].float(), grads[1]
        if step == 2:  # a new learning rate reuses the compiled pass
            for group in optimizer.param_groups + reference_optimizer.param_groups:
                group["lr"] = 3e-3
        optimizer.step()
        reference_optimizer.step()


@needs_compiler
def test_bf16_copy_adam_steps_as_adam_and_writes_the_copy(monkeypatch):
    from sb3_simplified_q.common import optimizers

    monkeypatch.setattr(optimizers, "COMPILED_STEP_MIN_NUMEL", 1)  # (the test's parameters are small)
    params, optimizer, reference, reference_optimizer = adam_pair()
    adam_steps(params, optimizer, reference, reference_optimizer)
    assert optimizers.ADAM_STEP_WITH_COPY.available, "the fused pass compiled"
    # the compiled pass rounds the update otherwise than Adam's kernel: a float32 ulp or so of the parameter per step
    # (an error in the formula is of the size of the step, 1e-2); the other parameter takes Adam's own step
    th.testing.assert_close(params[0], reference[0], rtol=1e-6, atol=1e-6)
    assert th.equal(params[1], reference[1])
    stamp, copy = params[0].bf16_copy
    assert copy.dtype == th.bfloat16 and th.equal(copy, params[0].detach().bfloat16())
    assert stamp == (params[0]._version, params[0].data_ptr()) and not hasattr(params[1], "bf16_copy")
    # Adam's state dict: the two optimisers load each other's
    state, reference_state = optimizer.state_dict(), reference_optimizer.state_dict()
    for index in (0, 1):
        assert state["state"][index].keys() == reference_state["state"][index].keys()
        assert float(state["state"][index]["step"]) == float(reference_state["state"][index]["step"]) == 4
    th.testing.assert_close(state["state"][0]["exp_avg_sq"], reference_state["state"][0]["exp_avg_sq"], rtol=1e-6, atol=0)
    optimizer.load_state_dict(deepcopy(reference_state))  # (a state dict holds the state's own tensors)
    with th.no_grad():
        params[0].copy_(reference[0])
    assert params[0].bf16_copy[0] != (params[0]._version, params[0].data_ptr())  # the copy is stale: a reader sees it
    adam_steps(params, optimizer, reference, reference_optimizer, n_steps=2)
    th.testing.assert_close(params[0], reference[0], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("case", ["weight_decay", "compilation fails", "small parameter"])
def test_bf16_copy_adam_falls_back_to_adams_step(monkeypatch, case):
    """Options the pass does not cover, no compiler, or a parameter below COMPILED_STEP_MIN_NUMEL: Adam's own step (bit
    for bit) and the copy cast after it."""
    from sb3_simplified_q.common import optimizers

    if case != "small parameter":
        monkeypatch.setattr(optimizers, "COMPILED_STEP_MIN_NUMEL", 1)
    if case == "compilation fails":

        def failing(*args):
            raise RuntimeError("no compiler")

        monkeypatch.setattr(optimizers.ADAM_STEP_WITH_COPY, "_compiled", failing)
    params, optimizer, reference, reference_optimizer = adam_pair(dict(weight_decay=0.1) if case == "weight_decay" else None)
    if case == "compilation fails":
        with pytest.warns(UserWarning, match="could not be compiled"):
            adam_steps(params, optimizer, reference, reference_optimizer)
        assert not optimizers.ADAM_STEP_WITH_COPY.available
    else:
        adam_steps(params, optimizer, reference, reference_optimizer)
    assert all(th.equal(a, b) for a, b in zip(params, reference))
    assert th.equal(params[0].bf16_copy[1], params[0].detach().bfloat16())
    with pytest.raises(ValueError, match="copied"):
        Bf16CopyAdam(params[1:], copied=params[:1])


def test_the_critic_reads_the_optimisers_bf16_copy():
    sq = model("bf16", cql_alpha=1.0, ntk_coef=0.2)
    assert isinstance(sq.critic.optimizer, Bf16CopyAdam) and isinstance(sq.actor.optimizer, th.optim.Adam)
    layers = [m for m in sq.critic.modules() if isinstance(m, EnsembleLinear)]
    assert len(layers) == 2 and all(p is layer.weight for p, layer in zip(sq.critic.optimizer.copied, layers))
    fill(sq)
    sq.train(gradient_steps=2, batch_size=sq.batch_size)
    for layer in layers:
        copy = layer.weight.bf16_copy[1]
        assert layer._bf16_weight() is copy and th.equal(copy, layer.weight.detach().bfloat16())
    sq.policy.load_state_dict(model("bf16").policy.state_dict())  # new weights: cast anew, not the stale copy
    for layer in layers:
        assert layer._bf16_weight() is not layer.weight.bf16_copy[1]
        assert th.equal(layer._bf16_weight(), layer.weight.detach().bfloat16())
    assert type(model(None).critic.optimizer) is th.optim.Adam  # float32: Adam
    # only weights of at least COMPILED_STEP_MIN_NUMEL elements (the compiled pass's) keep bfloat16 gradients
    wide = [m for m in model("bf16", qf=[1100, 1100]).critic.modules() if isinstance(m, EnsembleLinear)]
    assert [layer.weight.grad_dtype for layer in wide] == [th.float32, None]
    assert all(layer.weight.grad_dtype == th.float32 for layer in layers)


def test_native_bf16_reads_the_device():
    from sb3_simplified_q.common.performance import native_bf16

    assert native_bf16("cpu") == th.ops.mkldnn._is_mkldnn_bf16_supported()
    assert native_bf16(th.device("cpu")) == native_bf16("cpu")


def test_onednn_runs_needs_the_op_and_for_bf16_native_kernels(monkeypatch):
    from sb3_simplified_q.common import performance

    in_build = th.backends.mkldnn.is_available() and hasattr(th.ops.mkldnn, "_linear_pointwise")
    assert performance.onednn_runs("_linear_pointwise", th.float32) == in_build
    assert not performance.onednn_runs("_no_such_operator", th.float32)
    for native in (False, True):
        monkeypatch.setattr(performance, "native_bf16", lambda device, native=native: native)
        assert performance.onednn_runs("_linear_pointwise", th.bfloat16) == (in_build and native)
        assert performance.onednn_runs("_linear_pointwise", th.float32) == in_build


@pytest.mark.parametrize("native", [False, True])
@pytest.mark.parametrize("algo", ["simplified_q", "bc"])
def test_bf16_warns_where_the_device_emulates_it(monkeypatch, native, algo):
    import warnings

    from sb3_simplified_q import BC
    from sb3_simplified_q.common import performance

    seen = []
    monkeypatch.setattr(performance, "native_bf16", lambda device: seen.append(th.device(device)) or native)

    def make(mixed_precision):
        if algo == "bc":
            return BC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[32], mixed_precision=mixed_precision))
        return model(mixed_precision, qf=[32])

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        make("bf16")
        make(None)  # float32 never asks
    messages = [str(w.message) for w in caught if "no native bfloat16" in str(w.message)]
    assert seen == [th.device("cpu")]
    assert len(messages) == (0 if native else 1)
    if not native:
        assert "mixed_precision=None" in messages[0] and "cpu" in messages[0]


@pytest.mark.parametrize("native", [True, False])
def test_auto_mixed_precision_is_the_devices_native_precision(monkeypatch, native, tmp_path):
    """``"auto"`` (the default) runs bf16 where the device has native bf16, float32 elsewhere, and is resolved again on
    load; an explicit setting is kept."""
    from sb3_simplified_q import BC
    from sb3_simplified_q.common import performance
    from tests.conftest import REAL_AUTO_MIXED_PRECISION

    monkeypatch.setattr(performance, "auto_mixed_precision", REAL_AUTO_MIXED_PRECISION)
    monkeypatch.setattr(performance, "native_bf16", lambda device: native)
    expected = "bf16" if native else None
    for algo in (SimplifiedQ, BC):
        default = algo("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8]), seed=0)
        assert default.policy.mixed_precision == expected
        assert default.policy_kwargs["mixed_precision"] == "auto"  # the setting is saved, not its value here
        forced = algo("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8], mixed_precision=None), seed=0)
        assert forced.policy.mixed_precision is None
        default.save(tmp_path / "auto")
        monkeypatch.setattr(performance, "native_bf16", lambda device: not native)  # loaded on the other kind of CPU
        assert algo.load(tmp_path / "auto").policy.mixed_precision == ("bf16" if not native else None)
        monkeypatch.setattr(performance, "native_bf16", lambda device: native)
    if native:
        mlp = default.policy.actor.latent_pi
        assert isinstance(mlp, MixedPrecisionSequential) and mlp.autocast_dtype == th.bfloat16


def test_auto_mixed_precision_reads_this_cpu():
    from sb3_simplified_q.common import performance
    from tests.conftest import REAL_AUTO_MIXED_PRECISION

    assert REAL_AUTO_MIXED_PRECISION("cpu") == ("bf16" if performance.native_bf16("cpu") else None)
    assert performance.resolve_mixed_precision("bf16", "cpu") == "bf16"
    assert performance.resolve_mixed_precision(None, "cpu") is None


def test_auto_mixed_precision_leaves_other_policies_alone():
    from stable_baselines3.sac.policies import SACPolicy

    from sb3_simplified_q.common.performance import _takes_mixed_precision
    from sb3_simplified_q.simplified_q.policies import SimplifiedQPolicy

    assert _takes_mixed_precision(SimplifiedQPolicy) and not _takes_mixed_precision(SACPolicy)

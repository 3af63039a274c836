"""The norm block's fast paths (tested once, on sac_mabn.py: the copies are identical) against torch.nn.BatchNorm1d
and the BN / BRN equations: T mode as a group norm per feature, E mode as one scale and shift, the running statistics
from the group norm's 1 / sigma_B, and Batch Renorm's r and d folded into the affine."""

import copy

import pytest
import torch
from conftest import load_script, mlp_by_hand
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode

sac = load_script("sac_mabn.py")


def per_member_reference(norm, members: int, features: int) -> list[nn.BatchNorm1d]:
    """One torch.nn.BatchNorm1d per member with the member's slice of norm's parameters and statistics."""
    refs = []
    for e in range(members):
        ref = nn.BatchNorm1d(features, eps=norm.eps, momentum=norm.momentum).double()
        part = slice(e * features, (e + 1) * features)
        with torch.no_grad():
            ref.weight.copy_(norm.weight[part])
            ref.bias.copy_(norm.bias[part])
            ref.running_mean.copy_(norm.running_mean[part])
            ref.running_var.copy_(norm.running_var[part])
        refs.append(ref)
    return refs


@pytest.mark.parametrize("mode", ["T", "E"])
def test_member_batchnorm_output_stats_and_gradients_are_batchnorm1d(mode):
    # bugs caught: the running variance moved by the biased variance (or by 1/sigma_B^2 with eps left in), the momentum
    # convention flipped, E mode normalizing with the batch's statistics or leaving the affine out, T mode's gradient
    # treating the batch statistics as constants, num_batches_tracked not counting T passes
    torch.manual_seed(0)
    members, features, batch = 2, 5, 16
    norm = sac.MemberBatchNorm(members * features, eps=0.3, momentum=0.25).double()  # a large eps shows where it goes
    with torch.no_grad():
        norm.weight.uniform_(0.5, 2)
        norm.bias.uniform_(-1, 1)
        norm.running_mean.uniform_(-1, 1)
        norm.running_var.uniform_(0.5, 2)
    refs = per_member_reference(norm, members, features)
    norm.train(mode == "T")
    for ref in refs:
        ref.train(mode == "T")
    x = (torch.randn(members, features, batch, dtype=torch.double) * 3 + 1).requires_grad_()
    xr = x.detach().clone().requires_grad_()
    g = torch.randn(members, features, batch, dtype=torch.double)
    y = norm(x)
    (y * g).sum().backward()
    want = torch.stack([ref(xr[e].T).T for e, ref in enumerate(refs)])
    (want * g).sum().backward()
    torch.testing.assert_close(y, want)
    torch.testing.assert_close(x.grad, xr.grad)
    torch.testing.assert_close(norm.weight.grad, torch.cat([ref.weight.grad for ref in refs]))
    torch.testing.assert_close(norm.bias.grad, torch.cat([ref.bias.grad for ref in refs]))
    torch.testing.assert_close(norm.running_mean, torch.cat([ref.running_mean for ref in refs]))
    torch.testing.assert_close(norm.running_var, torch.cat([ref.running_var for ref in refs]))
    assert int(norm.num_batches_tracked) == (mode == "T")


def test_running_variance_of_a_constant_feature_goes_to_zero():
    # bug caught: the variance recovered from 1 / sqrt(var + eps) without taking eps back out, which leaves a dead
    # (constant) feature a running variance of about eps instead of 0
    norm = sac.MemberBatchNorm(2, eps=0.5, momentum=0.5)
    x = torch.stack([torch.full((8,), 3.0), torch.linspace(-1, 1, 8)])[None]  # feature 0 is constant
    for _ in range(30):
        norm(x)
    assert 0 <= norm.running_var[0] < 1e-6
    torch.testing.assert_close(norm.running_var[1], x[0, 1].var(), rtol=1e-5, atol=1e-6)


def test_batch_norm_refuses_a_batch_of_one_in_t_mode():
    # bug caught: T mode on one row normalizing to zeros and dividing the running variance's correction by zero
    with pytest.raises(ValueError, match="more than 1 value per channel"):
        sac.MemberBatchNorm(3)(torch.randn(1, 3, 1))


def test_batch_renorm_folded_affine_matches_the_formula_with_weight_and_bias():
    # bugs caught: r * weight or d * weight + bias folded wrong (invisible at weight 1, bias 0), r or d from the running
    # statistics after this batch's update instead of before it, r or d not detached
    torch.manual_seed(1)
    brn = sac.BatchRenorm(6, momentum=0.3, eps=1e-3, warmup_steps=0, rmax=1.6, dmax=0.7).double()
    with torch.no_grad():
        brn.weight.uniform_(0.5, 2)
        brn.bias.uniform_(-1, 1)
        brn.running_mean.uniform_(-1, 1)
        brn.running_var.uniform_(0.5, 2)
    old_mean, old_var = brn.running_mean.clone(), brn.running_var.clone()
    x = (
        torch.randn(2, 3, 32, dtype=torch.double) * torch.tensor([0.3, 1.0, 4.0]).double()[:, None] + 0.5
    ).requires_grad_()
    g = torch.randn_like(x)
    y = brn(x)
    (y * g).sum().backward()
    grads = [t.grad.clone() for t in (x, brn.weight, brn.bias)]

    xr = x.detach().clone().requires_grad_()
    w, b = brn.weight.detach().clone().requires_grad_(), brn.bias.detach().clone().requires_grad_()
    flat = xr.reshape(6, 32)
    mean, var = flat.mean(1), flat.var(1, unbiased=False)
    std, running_std = (var + 1e-3).sqrt(), (old_var + 1e-3).sqrt()
    r = (std / running_std).clamp(1 / 1.6, 1.6).detach()
    d = ((mean - old_mean) / running_std).clamp(-0.7, 0.7).detach()
    assert torch.any(r == 1.6) or torch.any(r == 1 / 1.6)  # the clip is exercised
    want = (((flat - mean[:, None]) / std[:, None] * r[:, None] + d[:, None]) * w[:, None] + b[:, None]).reshape(
        2, 3, 32
    )
    (want * g).sum().backward()
    torch.testing.assert_close(y, want)
    for got, expected in zip(grads, (xr.grad, w.grad, b.grad), strict=True):
        torch.testing.assert_close(got, expected)
    torch.testing.assert_close(brn.running_mean, 0.7 * old_mean + 0.3 * mean.detach())
    torch.testing.assert_close(brn.running_var, 0.7 * old_var + 0.3 * flat.detach().var(1, unbiased=True))


@pytest.mark.parametrize("position", ["after-linear", "before-linear"])
@pytest.mark.parametrize("mode", ["T", "E"])
def test_mlp_gradients_match_the_mlp_by_hand(position, mode):
    # bugs caught: a norm pass that fails on the members' shared input of before-linear (a stride-0 expanded tensor,
    # which a view cannot flatten) or normalizes over a member's features instead of each feature, an in-place op
    # that changes the input or a tensor the backward reads
    torch.manual_seed(2)
    mlp = sac.MLP(4, (8, 8), 3, sac.NormConfig("bn", position), members=2).double()
    with torch.no_grad():
        for layer in mlp.net:
            if isinstance(layer, sac.MemberBatchNorm):
                layer.running_mean.uniform_(-1, 1)
                layer.running_var.uniform_(0.5, 2)
                layer.weight.uniform_(0.5, 2)
                layer.bias.uniform_(-1, 1)
    reference = copy.deepcopy(mlp)
    x = torch.randn(10, 4, dtype=torch.double, requires_grad=True)
    xr = x.detach().clone().requires_grad_()
    keep = x.detach().clone()
    sac.set_mode(mlp, mode)
    y = mlp(x)
    g = torch.randn_like(y)
    (y * g).sum().backward()
    (mlp_by_hand(reference, xr, mode) * g).sum().backward()
    assert torch.equal(x.detach(), keep)
    torch.testing.assert_close(x.grad, xr.grad)
    for p, pr in zip(mlp.parameters(), reference.parameters(), strict=True):
        torch.testing.assert_close(p.grad, pr.grad)


class OpLog(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.ops = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops.append(func.overloadpacket.__name__)
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("kind", ["bn", "brn"])
def test_norm_passes_use_the_fast_kernels(kind):
    # bugs caught: a T pass back on batch norm's kernel, whose statistics loop on a [1, C, batch] tensor is scalar
    # (2-3x slower here); an E pass off it (its eval kernel is elementwise, and with autograd twice as fast as a
    # scale and shift folded from the running statistics); E and T passes that copy the activation (a reshape of a
    # non-contiguous view)
    norm = sac.make_norm(sac.NormConfig(kind, brn_warmup_steps=1), 2, 64)
    x = torch.randn(2, 64, 32)
    for mode in ["T", "T", "E"]:  # BatchRenorm: warm-up, then renormalizing
        norm.train(mode == "T")
        with OpLog() as log:
            norm(x)
        assert (
            ("native_batch_norm" in log.ops) == (mode == "E") and "clone" not in log.ops and "copy_" not in log.ops
        ), log.ops
        assert ("native_group_norm" in log.ops) == (mode == "T")


def test_norm_cost_stand_ins_are_what_its_docstring_says():
    # bugs caught in benchmark/norm_cost.py's --stand-ins (README's floor and fold figures): the fold's shift without
    # the scale (t = bias - running_mean), the fold applied to a T-mode layer, "one multiply" leaving a batch norm in
    norm_cost = load_script("benchmark/norm_cost.py")
    torch.manual_seed(0)
    mlp = sac.MLP(6, (8, 8), 3, sac.NormConfig(), members=2).double()
    with torch.no_grad():
        for layer in mlp.net:
            if isinstance(layer, sac.MemberBatchNorm):
                layer.weight.uniform_(0.5, 2), layer.bias.uniform_(-1, 1)
                layer.running_mean.uniform_(-1, 1), layer.running_var.uniform_(0.5, 2)
    x = torch.randn(16, 6, dtype=torch.float64)
    folded = norm_cost.folded_forward(sac)
    for training in (False, True):
        mlp.train(training)
        expected = copy.deepcopy(mlp)(x)  # a copy: T mode moves the running statistics
        torch.testing.assert_close(folded(copy.deepcopy(mlp), x), expected, rtol=1e-12, atol=1e-12)
    kernels = {}
    for variant in ("", "one multiply", "E folded"):
        step = norm_cost.update_step("bn", variant)
        with OpLog() as log:
            step(0)  # a critic update and two actor updates
        kernels[variant] = {op: log.ops.count(op) for op in ("native_group_norm", "native_batch_norm") if op in log.ops}
    assert kernels[""] == {"native_group_norm": 10, "native_batch_norm": 4}  # T: Actor-II, III, II, 2 x Actor-I
    assert kernels["one multiply"] == {}
    assert kernels["E folded"] == {"native_group_norm": 10}  # Critic-I's E passes folded away

"""The policy's linear layers by oneDNN (protocol/linear_kernels.py): PyTorch's arithmetic, other kernels."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from protocol import linear_kernels
from protocol.linear_kernels import Linear, usable, wanted

needs_onednn = pytest.mark.skipif(linear_kernels._onednn_linear is None, reason="this PyTorch has no oneDNN linear")


def relative_error(got: torch.Tensor, want: torch.Tensor) -> float:
    return float((got - want).abs().max() / want.abs().max())


@needs_onednn
def test_a_large_layers_output_and_gradients_are_pytorchs_to_float32_rounding():
    torch.manual_seed(0)
    layer = Linear(272, 256)
    x = torch.randn(512, 272, requires_grad=True)
    assert usable(x, layer.weight), "512 x 272 -> 256 is a product oneDNN should run"
    grad = torch.randn(512, 256)
    layer(x).backward(grad)
    got = [x.grad, layer.weight.grad, layer.bias.grad]
    x.grad = layer.weight.grad = layer.bias.grad = None
    want_out = F.linear(x, layer.weight, layer.bias)
    want_out.backward(grad)
    with torch.no_grad():
        assert relative_error(layer(x), want_out) < 1e-5
    for name, g, want in zip(("input", "weight", "bias"), got, [x.grad, layer.weight.grad, layer.bias.grad]):
        assert g is not None and relative_error(g, want) < 1e-5, name


@needs_onednn
def test_small_products_autocast_and_other_dtypes_stay_on_pytorchs_kernels():
    weight = torch.randn(256, 272, requires_grad=True)
    assert not usable(torch.randn(8, 272), weight)  # an actor's batch of 8: oneDNN's call costs more
    assert not usable(torch.randn(512, 272), torch.randn(4, 272))  # the action output
    assert not usable(torch.randn(512, 272, dtype=torch.float64), weight.double())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not usable(torch.randn(512, 272), weight)


@needs_onednn
def test_the_setting_decides_which_kernel_runs(monkeypatch):
    calls = []
    real = linear_kernels.onednn
    monkeypatch.setattr(linear_kernels, "onednn", lambda *args: calls.append(1) or real(*args))
    x = torch.randn(512, 272)
    with torch.no_grad():
        Linear(272, 256, use_onednn=False)(x)
        assert not calls
        Linear(272, 256)(x)
    assert calls


def test_the_policy_has_the_same_parameters_either_way_and_the_same_outputs():
    from protocol.config import EnvConfig, LearnerConfig
    from protocol.policy import build_policy
    from protocol.spaces import action_dim, observation_shapes

    env = EnvConfig(image_size=48, goal_mode="mask")
    shapes = observation_shapes(env)
    torch.manual_seed(0)
    fast = build_policy(shapes, action_dim(env), LearnerConfig(hidden=256, onednn_linear="on"))
    plain = build_policy(shapes, action_dim(env), LearnerConfig(hidden=256, onednn_linear="off"))
    plain.load_state_dict(fast.state_dict())  # the same keys and shapes
    obs = {k: torch.randint(0, 255, (512, *s), dtype=torch.uint8) if len(s) == 3 else torch.randn(512, *s)
           for k, s in shapes.items()}
    with torch.no_grad():
        (mean, _, value), (plain_mean, _, plain_value) = fast(obs), plain(obs)  # the log std is a parameter
    assert relative_error(mean, plain_mean) < 1e-5 and relative_error(value, plain_value) < 1e-5


def test_auto_takes_onednn_only_where_the_cpu_has_avx512(monkeypatch):
    # oneDNN made the update 1.15x faster on an AVX-512 EPYC and 0.94x on an AVX2-only one.
    for capability, chosen in (("AVX512", True), ("AVX2", False), ("DEFAULT", False)):
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda capability=capability: capability)
        assert wanted("auto") is chosen, capability
        assert wanted("on") and not wanted("off")
    with pytest.raises(ValueError, match="choose 'auto'"):
        wanted("true")


def test_a_policy_built_on_auto_follows_the_cpu(monkeypatch):
    from protocol.config import EnvConfig, LearnerConfig
    from protocol.policy import build_policy
    from protocol.spaces import action_dim, observation_shapes

    env = EnvConfig(image_size=48, goal_mode="mask")
    for capability in ("AVX512", "AVX2"):
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda capability=capability: capability)
        policy = build_policy(observation_shapes(env), action_dim(env), LearnerConfig(hidden=64))
        layers = [m for m in policy.modules() if isinstance(m, Linear)]
        assert layers and all(m.use_onednn is (capability == "AVX512") for m in layers), capability

"""The policy network: the meaning of the weights that ``PolicyWeights`` carries.

Actors act with it and the learner optimises it, so its architecture is part of the
protocol. As in the paper's code: a CNN (32@8x8/4, 64@4x4/2, 64@3x3/1; ``cnn_channels``
sets the first layer's width, the others twice it) over the image channels stacked (RGB
plus goal image or mask), a linear layer over the vector inputs (proprioception, one-hot
goal), concatenated into separate policy and value heads of two ``hidden``-unit layers.
Actions are Gaussian with a state-independent log std; the env clips them to [-1, 1] and
the log-probability is of the unclipped sample (as SB3 does).

The heads' activation (``learner.activation``: the paper's ReLU, or Tanh, SB3's default
for PPO) and the initialisation (``learner.init``: PyTorch's default, or SB3's orthogonal
scheme) are settings; the activation is part of the architecture that travels with the
weights, the initialisation only shapes version 0.
"""

from __future__ import annotations

import io
import math
from typing import Any

import numpy as np
import torch
from torch import nn

from protocol.linear_kernels import Linear, wanted

IMAGE_KEYS = ("rgb", "goal_image", "goal_mask")
HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)
# The order is part of the protocol: ``architecture["activation_id"]`` indexes it.
ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU}


def stack_channels_last(planes: list[torch.Tensor]) -> torch.Tensor:
    """(N, C_k, H, W) tensors -> their channels stacked, (N, sum C_k, H, W) in the channels-last layout.

    On the CPU, uint8 images are interleaved by OpenCV's ``merge``, 6x faster than PyTorch's
    transposing copy for a learner's batch (4096 48 px images with a mask: 15 against 93 ms of CPU,
    results/benchmarks/image_stacking.json); elsewhere, and for other dtypes, by PyTorch.
    """
    if not all(t.device.type == "cpu" and t.dtype == torch.uint8 and t.dim() == 4 for t in planes):
        return torch.cat(planes, dim=1).contiguous(memory_format=torch.channels_last)
    import cv2  # lazily: only a CPU policy's images need it

    n, _, height, width = planes[0].shape
    channels = [np.ascontiguousarray(t[:, c].numpy()).reshape(n * height, width)
                for t in planes for c in range(t.shape[1])]
    merged = cv2.merge(channels) if len(channels) > 1 else channels[0][..., None]
    return torch.from_numpy(merged.reshape(n, height, width, len(channels))).permute(0, 3, 1, 2)


def _relu() -> nn.ReLU:
    # In place: the layers before keep their inputs for the backward, not their outputs, so
    # the output can be rectified where it lies, one tensor less per layer and step.
    return nn.ReLU(inplace=True)


def _mlp(inputs: int, hidden: int, outputs: int, activation: type[nn.Module], onednn: bool) -> nn.Sequential:
    return nn.Sequential(
        Linear(inputs, hidden, onednn), activation(), Linear(hidden, hidden, onednn), activation(),
        Linear(hidden, outputs, onednn),
    )


def activation_name(architecture: dict[str, int]) -> str:
    """The heads' activation an ``architecture`` dict names (older weights, without one: tanh)."""
    names = list(ACTIVATIONS)
    index = int(architecture.get("activation_id", 0))
    if not 0 <= index < len(names):
        raise ValueError(f"architecture activation_id {index} is unknown; this code knows {names}")
    return names[index]


def sb3_orthogonal_init(policy: GoalConditionedPolicy) -> None:
    """Stable-baselines3's ``ortho_init``: orthogonal weights, zero biases; gain sqrt(2) in the
    feature extractors and hidden layers, 0.01 on the action output, 1 on the value output."""
    def orthogonal(layer: nn.Linear | nn.Conv2d, gain: float) -> None:
        # Drawn on a contiguous tensor: orthogonal_ cannot view the channels-last conv weights.
        with torch.no_grad():
            layer.weight.copy_(nn.init.orthogonal_(torch.empty(layer.weight.shape), gain=gain))
            if layer.bias is not None:
                layer.bias.zero_()

    for module in (policy.cnn, policy.image_head, policy.vector_head, policy.policy_head, policy.value_head):
        for layer in module.modules():
            if isinstance(layer, (nn.Linear, nn.Conv2d)):
                orthogonal(layer, 2 ** 0.5)
    for head, gain in ((policy.policy_head, 0.01), (policy.value_head, 1.0)):
        last: nn.Linear = head[-1]  # type: ignore[assignment]
        orthogonal(last, gain)


class GoalConditionedPolicy(nn.Module):
    def __init__(
        self,
        obs_shapes: dict[str, tuple[int, ...]],
        action_dim: int,
        hidden: int = 512,
        vector_features: int = 16,
        image_features: int = 256,
        log_std_init: float = 0.0,
        activation: str = "tanh",
        cnn_channels: int = 32,
        onednn_linear: str = "auto",
    ) -> None:
        super().__init__()
        self.obs_shapes = {k: tuple(v) for k, v in obs_shapes.items()}
        self.image_keys = [k for k in IMAGE_KEYS if k in obs_shapes]
        self.vector_keys = sorted(k for k in obs_shapes if k not in IMAGE_KEYS)
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation {activation!r} is unknown; choose one of {list(ACTIVATIONS)}")
        self.architecture = {
            "action_dim": action_dim, "hidden": hidden, "vector_features": vector_features,
            "image_features": image_features, "activation_id": list(ACTIVATIONS).index(activation),
            "cnn_channels": cnn_channels,
        }
        channels = sum(obs_shapes[k][0] for k in self.image_keys)
        height, width = obs_shapes["rgb"][1:]
        self.cnn = nn.Sequential(
            nn.Conv2d(channels, cnn_channels, 8, stride=4), _relu(),
            nn.Conv2d(cnn_channels, 2 * cnn_channels, 4, stride=2), _relu(),
            nn.Conv2d(2 * cnn_channels, 2 * cnn_channels, 3, stride=1), _relu(),
            nn.Flatten(),
        )
        with torch.no_grad():
            flat = self.cnn(torch.zeros(1, channels, height, width)).shape[1]
        # Channels-last conv weights run the CNN about 10-15% faster on CPU (measured in
        # benchmarks/parts/ppo_update.py); the values, state dict keys and shapes are unchanged.
        self.cnn.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        # The linear layers may run their large CPU products by oneDNN (protocol/linear_kernels.py).
        onednn = wanted(onednn_linear)
        self.image_head = nn.Sequential(Linear(flat, image_features, onednn), _relu())
        vector_size = sum(int(np.prod(obs_shapes[k])) for k in self.vector_keys)
        self.vector_head = nn.Sequential(Linear(vector_size, vector_features, onednn), _relu())
        features = image_features + vector_features
        self.policy_head = _mlp(features, hidden, action_dim, ACTIVATIONS[activation], onednn)
        self.value_head = _mlp(features, hidden, 1, ACTIVATIONS[activation], onednn)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(log_std_init)))
        # Small initial actions, as SB3 initialises its action head.
        last_layer: nn.Linear = self.policy_head[-1]  # type: ignore[assignment]
        nn.init.orthogonal_(last_layer.weight, gain=0.01)
        nn.init.zeros_(last_layer.bias)

    def model_inputs(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Observations -> (images, vectors): the image channels stacked as they came (uint8
        from the env) in the channels-last layout of the CNN's weights, and the vector inputs
        as float. The learner makes them once per batch and indexes its minibatches out of
        them (indexing keeps the layout): changing the layout is a transposing copy, 15% of
        a CPU update when it was made for every minibatch."""
        images = stack_channels_last([obs[k] for k in self.image_keys])
        vectors = torch.cat([obs[k].float().flatten(1) for k in self.vector_keys], dim=1)
        return images, vectors

    def features_of(self, images: torch.Tensor, vectors: torch.Tensor) -> torch.Tensor:
        # Scaled in place in a float copy: one new tensor, not two (the same values as
        # ``images.float() / 255``; a learner's minibatch of 84 px images: a third of the time).
        scaled = images.to(torch.float32, copy=True).div_(255.0)
        return torch.cat([self.image_head(self.cnn(scaled)), self.vector_head(vectors)], dim=1)

    @staticmethod
    def image_rows(images: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """``images[index]`` of :meth:`model_inputs`' channels-last images, the same values and
        layout: whole rows of their (N, H, W, C) view copied by ``index_select``, viewed back as
        (N, C, H, W). Indexing the channels-last tensor itself runs element by element, several
        times slower (a learner's minibatch of 64 images at 84 px: 2 ms against 0.1-0.4 ms)."""
        return images.permute(0, 2, 3, 1).index_select(0, index).permute(0, 3, 1, 2)

    def features(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.features_of(*self.model_inputs(obs))

    def heads(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Features -> (action mean, action log std, value)."""
        mean = self.policy_head(feats)
        return mean, self.log_std.expand_as(mean), self.value_head(feats).squeeze(-1)

    def forward(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.heads(self.features(obs))

    def distribution_of(
        self, images: torch.Tensor, vectors: torch.Tensor
    ) -> tuple[torch.distributions.Normal, torch.Tensor]:
        """The action distribution and the value, from :meth:`model_inputs`."""
        mean, log_std, value = self.heads(self.features_of(images, vectors))
        return torch.distributions.Normal(mean, log_std.exp()), value

    def distribution(self, obs: dict[str, torch.Tensor]) -> tuple[torch.distributions.Normal, torch.Tensor]:
        return self.distribution_of(*self.model_inputs(obs))

    def evaluate(
        self, images: torch.Tensor, vectors: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(log_prob, entropy, value) of given actions from :meth:`model_inputs`, for the PPO loss."""
        dist, value = self.distribution_of(images, vectors)
        return dist.log_prob(actions).sum(-1), dist.entropy().sum(-1), value

    @torch.inference_mode()
    def act(
        self, obs: dict[str, np.ndarray], deterministic: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Batched numpy observations -> (actions, log_probs, values) as numpy.

        The same Gaussian as :meth:`distribution`, written out: building a
        ``torch.distributions.Normal`` and checking its arguments cost an actor at 64 px a
        seventh of its forward pass on a CPU (``benchmarks/parts/policy_act.py``).
        """
        device = self.log_std.device
        tensors = {k: torch.as_tensor(np.asarray(obs[k])).to(device) for k in self.obs_shapes}
        mean, log_std, value = self(tensors)
        noise = torch.zeros_like(mean) if deterministic else torch.randn_like(mean)
        action = mean + noise * log_std.exp()
        if not bool(torch.isfinite(action).all()):
            raise ValueError("the policy's actions are not all finite: its weights have diverged (NaN or inf); "
                             "lower learner.learning_rate or resume from an earlier checkpoint")
        # log N(action; mean, std) = -noise^2 / 2 - log std - log sqrt(2 pi), per dimension.
        log_prob = (noise.square().mul_(-0.5) - log_std - HALF_LOG_2PI).sum(-1)
        return action.cpu().numpy(), log_prob.cpu().numpy(), value.cpu().numpy()

    @torch.inference_mode()
    def value(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        tensors = {k: torch.as_tensor(np.asarray(obs[k])).to(self.log_std.device) for k in self.obs_shapes}
        return self(tensors)[2].cpu().numpy()


def build_policy(obs_shapes: dict[str, tuple[int, ...]], action_dim: int, learner_cfg: Any) -> GoalConditionedPolicy:
    policy = GoalConditionedPolicy(
        obs_shapes, action_dim, hidden=learner_cfg.hidden, vector_features=learner_cfg.vector_features,
        log_std_init=learner_cfg.log_std_init, activation=learner_cfg.activation,
        cnn_channels=learner_cfg.cnn_channels, onednn_linear=learner_cfg.onednn_linear,
    )
    if learner_cfg.init == "sb3":
        sb3_orthogonal_init(policy)
    return policy


def state_to_bytes(policy: nn.Module) -> bytes:
    buffer = io.BytesIO()
    torch.save({k: v.detach().cpu() for k, v in policy.state_dict().items()}, buffer)
    return buffer.getvalue()


def load_state_bytes(policy: nn.Module, data: bytes) -> None:
    """Load weights published by the learner; ``weights_only`` refuses anything but tensors."""
    state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    policy.load_state_dict(state)

"""Deterministic, fast inference of an SB3 policy's deterministic action: its MLP in float64 numpy.

SB3's ``model.predict`` runs the actor in float32 torch, through per-call overhead (mode switches,
distribution objects, tensor conversion) of about 0.1-0.3 ms, and float32 matrix products whose
last bits depend on the CPU's kernels (AVX2, AVX-512) and thread count. In a closed loop those bits
matter: the shipped residual policies' test metrics moved by up to 4% (peak ``|u2|``) between the
machine that wrote ``models/*/eval.json`` and a fresh clone on another, with the same code and
package versions. :class:`NumpyActor` evaluates the same network from the same weights in float64:
a difference of one ulp then stays far below every printed digit, the result does not depend on
torch's threads, and a step costs a few microseconds.

Supported: the MLP actors of SAC, TD3, TQC and DDPG (``latent_pi`` + ``mu`` + ``tanh``, or TD3's
``mu`` with its own ``Tanh``) and of PPO/A2C with a Gaussian action (``mlp_extractor.policy_net`` +
``action_net``, clipped to the action bounds), with ``FlattenExtractor`` features, ReLU/Tanh/LeakyReLU/ELU
activations and no gSDE; :func:`numpy_actor` returns ``None`` for anything else (the caller keeps
``model.predict``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["NumpyActor", "StackedActor", "numpy_actor", "stack_actors"]


def _activation(module) -> tuple[str, float] | None:
    from torch import nn

    if isinstance(module, nn.ReLU):
        return ("relu", 0.0)
    if isinstance(module, nn.Tanh):
        return ("tanh", 0.0)
    if isinstance(module, nn.LeakyReLU):
        return ("leaky_relu", float(module.negative_slope))
    if isinstance(module, nn.ELU):
        return ("elu", float(module.alpha))
    if isinstance(module, (nn.Identity, nn.Flatten)):
        return ("identity", 0.0)
    return None


def _layers(modules) -> list[tuple] | None:
    """``[("linear", W, b) | (activation, param)]`` for a chain of torch modules; ``None`` if unsupported."""
    from torch import nn

    out: list[tuple] = []
    for m in modules:
        if isinstance(m, nn.Sequential):
            sub = _layers(list(m))
            if sub is None:
                return None
            out += sub
        elif isinstance(m, nn.Linear):
            w = m.weight.detach().cpu().numpy().astype(np.float64)
            b = m.bias.detach().cpu().numpy().astype(np.float64) if m.bias is not None else np.zeros(w.shape[0])
            out.append(("linear", np.ascontiguousarray(w.T), b))
        else:
            act = _activation(m)
            if act is None:
                return None
            if act[0] != "identity":
                out.append(act)
    return out


def _apply_activation(layer: tuple, x: np.ndarray) -> np.ndarray:
    """One activation layer of :func:`_layers` (``(kind, parameter)``) on ``x``, in float64."""
    kind = layer[0]
    if kind == "relu":
        return np.maximum(x, 0.0)
    if kind == "tanh":
        return np.tanh(x)
    if kind == "leaky_relu":
        return np.where(x >= 0.0, x, layer[1] * x)
    if kind == "elu":
        return np.where(x > 0.0, x, layer[1] * np.expm1(np.minimum(x, 0.0)))
    return x


class NumpyActor:
    """``act(features) -> actions`` of one SB3 policy, in float64 numpy (see the module docstring).

    :param layers: the chain from :func:`_layers`.
    :param squash: ``tanh`` of the output (SAC, TQC) before mapping to ``[low, high]``.
    :param low, high: the action space bounds (the output is clipped to them when not squashed).
    """

    def __init__(self, layers: list[tuple], squash: bool, low: np.ndarray, high: np.ndarray):
        self.layers = layers
        self.squash = squash
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        self.n_in = next(layer[1].shape[0] for layer in layers if layer[0] == "linear")

    def signature(self) -> tuple:
        """What two actors must share to run as one :class:`StackedActor`: the layer kinds, shapes and
        parameters, the squashing and the action bounds (everything but the weights)."""
        kinds = tuple((layer[0], layer[1].shape, layer[2].shape) if layer[0] == "linear" else layer for layer in self.layers)
        return (kinds, self.squash, tuple(self.low.tolist()), tuple(self.high.tolist()))

    def __call__(self, features: np.ndarray) -> np.ndarray:
        x = np.asarray(features, dtype=np.float64).reshape(-1, self.n_in)
        for layer in self.layers:
            x = x @ layer[1] + layer[2] if layer[0] == "linear" else _apply_activation(layer, x)
        if self.squash:
            x = np.tanh(x)
            return self.low + 0.5 * (x + 1.0) * (self.high - self.low)
        return np.clip(x, self.low, self.high)


def numpy_actor(model: Any) -> NumpyActor | None:
    """The float64 actor of an SB3 model's deterministic action, or ``None`` if its policy is not supported."""
    try:
        from gymnasium import spaces
        from stable_baselines3.common.torch_layers import FlattenExtractor
        from torch import nn
    except ImportError:  # pragma: no cover - torch and SB3 come together
        return None
    policy = getattr(model, "policy", None)
    space = getattr(model, "action_space", None)
    if policy is None or not isinstance(space, spaces.Box) or getattr(model, "use_sde", False):
        return None
    actor = getattr(policy, "actor", None)
    if actor is not None:  # SAC, TQC (latent_pi + mu, squashed), TD3/DDPG (mu ends with Tanh)
        if not isinstance(getattr(actor, "features_extractor", None), FlattenExtractor):
            return None
        if hasattr(actor, "latent_pi"):
            if getattr(actor, "use_sde", False):
                return None
            layers = _layers([actor.latent_pi, actor.mu])
            squash = True
        else:
            layers = _layers([actor.mu])
            squash = False
            if layers and layers[-1][0] == "tanh":  # TD3's mu ends in Tanh: keep the same unscaling as SB3
                layers, squash = layers[:-1], True
        if not layers:
            return None
        return NumpyActor(layers, squash, space.low, space.high)
    mlp = getattr(policy, "mlp_extractor", None)
    net = getattr(policy, "action_net", None)
    if mlp is None or not isinstance(net, nn.Linear) or not hasattr(mlp, "policy_net"):
        return None
    from stable_baselines3.common.distributions import DiagGaussianDistribution

    if not isinstance(getattr(policy, "action_dist", None), DiagGaussianDistribution):
        return None
    fe = getattr(policy, "pi_features_extractor", None) or getattr(policy, "features_extractor", None)
    if not isinstance(fe, FlattenExtractor):
        return None
    layers = _layers([mlp.policy_net, net])
    if not layers:
        return None
    return NumpyActor(layers, bool(getattr(policy, "squash_output", False)), space.low, space.high)


class StackedActor:
    """Several :class:`NumpyActor` of one architecture (a family of training seeds) as one call:
    ``actor(features (k n, n_in)) -> actions (k n, m)``, rows ``[j n, (j + 1) n)`` through actor ``j``.

    Each linear layer is one ``np.matmul`` of the stacked ``(k, n, in) @ (k, in, out)``, which runs
    the same BLAS call per actor as the actor's own ``x @ W`` on its rows (so each block equals its
    actor's output bitwise; ``tests/test_compare.py`` checks it); activations are elementwise.
    Build it with :func:`stack_actors`.
    """

    def __init__(self, actors: list[NumpyActor]):
        first = actors[0]
        self.k = len(actors)
        self.squash, self.low, self.high, self.n_in = first.squash, first.low, first.high, first.n_in
        self.layers: list[tuple] = []
        for j, layer in enumerate(first.layers):
            if layer[0] == "linear":
                W = np.ascontiguousarray(np.stack([a.layers[j][1] for a in actors]))
                b = np.stack([a.layers[j][2] for a in actors])[:, None, :]
                self.layers.append(("linear", W, b))
            else:
                self.layers.append(layer)

    def __call__(self, features: np.ndarray) -> np.ndarray:
        x = np.asarray(features, dtype=np.float64).reshape(self.k, -1, self.n_in)
        for layer in self.layers:
            x = np.matmul(x, layer[1]) + layer[2] if layer[0] == "linear" else _apply_activation(layer, x)
        x = x.reshape(-1, x.shape[-1])
        if self.squash:
            x = np.tanh(x)
            return self.low + 0.5 * (x + 1.0) * (self.high - self.low)
        return np.clip(x, self.low, self.high)


def stack_actors(actors: list[Any]) -> StackedActor | None:
    """One :class:`StackedActor` of two or more :class:`NumpyActor` with one :meth:`~NumpyActor.signature`;
    ``None`` if there are fewer, one is not a ``NumpyActor`` or their architectures differ."""
    if len(actors) < 2 or not all(isinstance(a, NumpyActor) for a in actors):
        return None
    if len({a.signature() for a in actors}) != 1:
        return None
    return StackedActor(list(actors))

"""Deterministic, fast inference of an SB3 policy's deterministic action: its MLP in float64 numpy.

SB3's ``model.predict`` runs the actor in float32 torch, through per-call overhead (mode switches,
distribution objects, tensor conversion) of about 0.1-0.3 ms, and float32 matrix products whose
last bits depend on the CPU's kernels (AVX2, AVX-512) and thread count. In a closed loop those bits
matter: the shipped residual policies' test metrics moved by up to 4% (peak ``|u2|``) between the
machine that wrote ``models/*/eval.json`` and a fresh clone on another, with the same code and
package versions. :class:`NumpyActor` evaluates the same network from the same weights in float64:
a difference of one ulp then stays far below every printed digit, the result does not depend on
torch's threads, and a step costs a few microseconds.

Each linear layer sums its products in one fixed order, not in BLAS's: ``y = (((0 + x_0 W_0) + x_1
W_1) + ...) + b``, term by term in the order of the inputs (:func:`dense`). BLAS's order depends on
the CPU's kernel (OpenBLAS picks one per CPU: Haswell, SkylakeX, Zen, ...), so the same weights gave
actions that differed in their last bits from one machine to the next; in a fixed order they do not
(IEEE products and sums, no fused multiply-add). With numba the sum is one compiled loop that reads
the weights in float32 (the precision they were trained in, converted exactly; half the memory to
stream per step), about twice as fast as BLAS on the five DAgger networks (256 wide) of a seed group; without numba,
or with ``CHAINED_ENV_BACKEND=numpy``, a numpy loop over the inputs computes the same bits, slower
(every finite result, zeros' signs included; only a NaN's sign bit may differ where two NaNs meet in
one sum, as LLVM may swap an addition's operands).

Supported: the MLP actors of SAC, TD3, TQC and DDPG (``latent_pi`` + ``mu`` + ``tanh``, or TD3's
``mu`` with its own ``Tanh``) and of PPO/A2C with a Gaussian action (``mlp_extractor.policy_net`` +
``action_net``, clipped to the action bounds), with ``FlattenExtractor`` features, ReLU/Tanh/LeakyReLU/ELU
activations and no gSDE; :func:`numpy_actor` returns ``None`` for anything else (the caller keeps
``model.predict``).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

__all__ = ["InferenceModel", "NumpyActor", "StackedActor", "dense", "numpy_actor", "read_inference_model", "stack_actors"]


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


def _dense_rows_py(x, W, b, out):
    """``out[j, r] = (sum over i, in order, of x[j, r, i] W[j, i]) + b[j]``, each sum from 0.0 (see
    :func:`dense`); ``W`` float32 or float64, everything else float64, all C-contiguous."""
    k, n, n_in = x.shape
    n_out = W.shape[2]
    for j in range(k):
        for r in range(n):
            acc = out[j, r]
            for o in range(n_out):
                acc[o] = 0.0
            for i in range(n_in):
                xi = x[j, r, i]
                w = W[j, i]
                for o in range(n_out):
                    acc[o] += xi * np.float64(w[o])
            for o in range(n_out):
                acc[o] += b[j, o]


@functools.cache
def _compiled_dense():
    """The compiled :func:`_dense_rows_py` (``None`` without numba); from numba's disk cache when warm."""
    from chained_env.jit import compiled, noalias_options

    return compiled(_dense_rows_py, **noalias_options())


def _dense_numpy(x: np.ndarray, W: np.ndarray, b: np.ndarray) -> np.ndarray:
    """:func:`_dense_rows_py` in numpy: one product and one sum per input, in the same order (the same
    bits; like the compiled loop and BLAS, silent on overflow and NaN: the actions are checked downstream)."""
    acc = np.zeros(x.shape[:2] + (W.shape[2],))
    with np.errstate(over="ignore", invalid="ignore", under="ignore"):
        for i in range(x.shape[2]):
            acc += x[:, :, i, None] * W[:, None, i, :]
        return acc + b[:, None, :]


def dense(x: np.ndarray, W: np.ndarray, b: np.ndarray, backend: str | None = None) -> np.ndarray:
    """``x @ W + b`` of ``k`` stacked layers, ``x (k, n, in)``, ``W (k, in, out)`` (float32 or
    float64: exact values), ``b (k, out)`` -> ``(k, n, out)`` float64, with every output's sum in one
    fixed order: ``(((0 + x_0 W_0) + x_1 W_1) + ...) + b``, an IEEE product and sum per input. So
    the result does not depend on the CPU, on BLAS or on ``k`` (block ``j`` is what ``j``'s layer
    gives alone). ``backend``: ``"numba"`` (one compiled loop), ``"numpy"`` (a loop over the
    inputs; the same bits, but for a NaN's sign where two NaNs meet in one sum), ``None``/``"auto"``
    (:func:`chained_env.jit.resolve_backend`)."""
    from chained_env.jit import resolve_backend

    W = np.ascontiguousarray(W if W.dtype in (np.float32, np.float64) else W.astype(np.float64))
    return _forward([("linear",)], [(W, np.ascontiguousarray(b, dtype=np.float64))], x, resolve_backend(backend))


def _forward(layers: list[tuple], weights: list[tuple | None], x: np.ndarray, backend: str) -> np.ndarray:
    """The chain ``layers`` on ``x (k, n, in)``: :func:`dense` with ``weights[j] = (W, b)`` for a
    linear layer (``None`` for an activation); the compiled kernel called directly (no per-layer checks)."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    kernel = _compiled_dense() if backend == "numba" else None
    for layer, wb in zip(layers, weights):
        if wb is None:
            x = _apply_activation(layer, x)
        elif kernel is not None:
            out = np.empty(x.shape[:2] + (wb[0].shape[2],))
            kernel(x, wb[0], wb[1], out)
            x = out
        else:
            x = _dense_numpy(x, np.asarray(wb[0], dtype=np.float64), wb[1])
    return x


def _kernel_weights(W: np.ndarray) -> np.ndarray:
    """``W`` as float32 when that is exact (trained weights are float32), else float64: what :func:`dense` reads."""
    w32 = W.astype(np.float32)
    return np.ascontiguousarray(w32 if np.array_equal(w32.astype(np.float64), W) else W)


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
        from chained_env.jit import resolve_backend

        self.layers = layers
        self.squash = squash
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        self.n_in = next(layer[1].shape[0] for layer in layers if layer[0] == "linear")
        #: :func:`dense`'s backend (resolved once, here) and its ``(W, b)`` of each linear layer.
        self.backend = resolve_backend(None)
        weights = _kernel_weights if self.backend == "numba" else np.ascontiguousarray
        self._dense = [(weights(layer[1])[None], layer[2][None]) if layer[0] == "linear" else None for layer in layers]

    def signature(self) -> tuple:
        """What two actors must share to run as one :class:`StackedActor`: the layer kinds, shapes and
        parameters, the squashing, the action bounds and :func:`dense`'s backend (everything but the weights)."""
        kinds = tuple((layer[0], layer[1].shape, layer[2].shape) if layer[0] == "linear" else layer for layer in self.layers)
        return (kinds, self.squash, tuple(self.low.tolist()), tuple(self.high.tolist()), self.backend)

    def __call__(self, features: np.ndarray) -> np.ndarray:
        x = _forward(self.layers, self._dense, np.asarray(features, dtype=np.float64).reshape(1, -1, self.n_in),
                     self.backend)[0]
        if self.squash:
            x = np.tanh(x)
            return self.low + 0.5 * (x + 1.0) * (self.high - self.low)
        return np.clip(x, self.low, self.high)


def numpy_actor(model: Any) -> NumpyActor | None:
    """The float64 actor of an SB3 model's deterministic action, or ``None`` if its policy is not supported."""
    if isinstance(model, InferenceModel):
        return model.actor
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

    Each linear layer is one :func:`dense` call on the stacked ``(k, n, in)`` rows and ``(k, in, out)``
    weights, whose every output is summed in the same fixed order as the actor's own call on its rows
    (so each block equals its actor's output bitwise; ``tests/test_compare.py`` checks it);
    activations are elementwise. Build it with :func:`stack_actors`.
    """

    def __init__(self, actors: list[NumpyActor]):
        first = actors[0]
        self.k = len(actors)
        self.squash, self.low, self.high, self.n_in = first.squash, first.low, first.high, first.n_in
        self.backend = first.backend
        self.layers: list[tuple] = []
        self._dense: list[tuple | None] = []
        for j, layer in enumerate(first.layers):
            if layer[0] == "linear":
                W = np.ascontiguousarray(np.stack([a._dense[j][0][0] for a in actors]))
                b = np.ascontiguousarray(np.stack([a._dense[j][1][0] for a in actors]))
                self.layers.append(("linear", W, b))
                self._dense.append((W, b))
            else:
                self.layers.append(layer)
                self._dense.append(None)

    def __call__(self, features: np.ndarray) -> np.ndarray:
        x = _forward(self.layers, self._dense, np.asarray(features, dtype=np.float64).reshape(self.k, -1, self.n_in),
                     self.backend)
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


# -- an SB3 save read for its actor, without torch ---------------------------------------------------------
#: The SB3 policy classes :func:`read_inference_model` reads (module, class name in the save).
_READABLE_POLICIES = {"sac": ("stable_baselines3.sac.policies", "SACPolicy"),
                      "td3": ("stable_baselines3.td3.policies", "TD3Policy")}
#: ``policy_kwargs`` entries it understands (anything else: the save is loaded by SB3).
_READABLE_KWARGS = {":type:", ":serialized:", "net_arch", "activation_fn", "use_sde", "n_critics",
                    "share_features_extractor"}
_ACTIVATIONS = {"<class 'torch.nn.modules.activation.ReLU'>": ("relu", 0.0),
                "<class 'torch.nn.modules.activation.Tanh'>": ("tanh", 0.0)}


class InferenceModel:
    """An SB3 save as far as the float64 deterministic actor needs it: :attr:`actor` (the
    :class:`NumpyActor` that :func:`numpy_actor` would build from the loaded model, from the same
    float32 weights: the same arrays, the same actions bitwise), ``observation_space`` and
    ``action_space``, read without importing torch or SB3 (:func:`read_inference_model`).

    Anything else (``predict``, ``policy``, ``save``, ...) is the real SB3 model's, loaded on first
    use (:func:`train.registry.load_sb3`), so the object stands in for the model everywhere. Torch's
    CPU threads are set to :attr:`torch_threads` then (when not ``None``; ``train.compare_run`` sets
    it), as they would have been for a model loaded up front.
    """

    def __init__(self, path, algo: str, device: str, actor: NumpyActor, observation_space, action_space):
        self.path, self.algo, self.device = path, algo, device
        self.actor, self.observation_space, self.action_space = actor, observation_space, action_space
        self.torch_threads: int | None = None
        self._sb3 = None

    def sb3_model(self):
        """The SB3 model itself (loaded once, on first use)."""
        if self._sb3 is None:
            from train.registry import load_sb3

            if self.torch_threads is not None:
                import torch

                torch.set_num_threads(self.torch_threads)
            self._sb3 = load_sb3(self.algo, self.path, self.device)
        return self._sb3

    def __getattr__(self, name: str):
        if name.startswith("__") or name in ("_sb3", "path", "algo", "device", "actor", "torch_threads"):
            raise AttributeError(name)
        return getattr(self.sb3_model(), name)


class _StateDictUnpickler:
    """Reads the ``state_dict`` pickle of a ``torch.save`` zip (``<archive>/data.pkl`` and its
    ``data/<key>`` storages) into float32/float64 numpy arrays, refusing every other class."""

    _DTYPES = {"FloatStorage": np.float32, "DoubleStorage": np.float64}

    @classmethod
    def load(cls, blob: bytes) -> dict[str, np.ndarray] | None:
        import io
        import pickle
        import zipfile
        from collections import OrderedDict

        with zipfile.ZipFile(io.BytesIO(blob)) as z:
            names = z.namelist()
            pkl = [n for n in names if n.endswith("/data.pkl")]
            if len(pkl) != 1:
                return None
            root = pkl[0][: -len("data.pkl")]
            if root + "byteorder" in names and z.read(root + "byteorder").strip() != b"little":
                return None
            dtypes = cls._DTYPES

            class _Unpickler(pickle.Unpickler):
                def find_class(self, module, name):
                    if (module, name) == ("collections", "OrderedDict"):
                        return OrderedDict
                    if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
                        return _rebuild_tensor
                    if module == "torch" and name in dtypes:
                        return name
                    raise pickle.UnpicklingError(f"{module}.{name}")

                def persistent_load(self, pid):
                    kind, storage, key, _location, numel = pid
                    if kind != "storage" or storage not in dtypes:
                        raise pickle.UnpicklingError(str(pid))
                    data = np.frombuffer(z.read(f"{root}data/{key}"), dtype=np.dtype(dtypes[storage]).newbyteorder("<"))
                    return data[: int(numel)]

            try:
                out = _Unpickler(io.BytesIO(z.read(pkl[0]))).load()
            except (pickle.UnpicklingError, ValueError, KeyError, TypeError):
                return None
        return out if isinstance(out, dict) else None


def _rebuild_tensor(storage, offset, size, stride, *_):
    if not isinstance(storage, np.ndarray):
        raise TypeError("not a storage")
    item = storage.itemsize
    view = np.lib.stride_tricks.as_strided(storage[int(offset):], shape=tuple(size),
                                           strides=tuple(int(s) * item for s in stride))
    return np.array(view)  # (a copy: owns its memory)


def _linear_chain(sd: dict, prefix: str, act: tuple, final_activation: bool) -> list[tuple] | None:
    """The :func:`_layers` chain of SB3's ``create_mlp`` Sequential at ``prefix`` (Linear at even
    indices, the activation after each, none after the last unless ``final_activation``)."""
    idx = sorted({int(k[len(prefix):].split(".")[0]) for k in sd if k.startswith(prefix)})
    if idx != list(range(0, 2 * len(idx), 2)) or any(f"{prefix}{i}.{w}" not in sd for i in idx for w in ("weight", "bias")):
        return None
    out: list[tuple] = []
    for j, i in enumerate(idx):
        w = sd[f"{prefix}{i}.weight"].astype(np.float64)
        b = sd[f"{prefix}{i}.bias"].astype(np.float64)
        if w.ndim != 2 or b.shape != (w.shape[0],):
            return None
        out.append(("linear", np.ascontiguousarray(w.T), b))
        if final_activation or j < len(idx) - 1:
            out.append(act)
    return out


def read_inference_model(path, algo: str, device: str = "cpu") -> InferenceModel | None:
    """An SB3 SAC or TD3 save (``MlpPolicy``: flattened Box observations, ReLU or Tanh, no gSDE) as an
    :class:`InferenceModel`, read without torch; ``None`` for anything else (load it with SB3).
    A pickle (the spaces): load only files you trust."""
    import base64
    import json
    import pickle
    import zipfile

    if algo not in _READABLE_POLICIES:
        return None
    try:
        with zipfile.ZipFile(path) as z:
            data = json.loads(z.read("data"))
            blob = z.read("policy.pth")
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None
    module, cls = _READABLE_POLICIES[algo]
    pc = data.get("policy_class", {})
    if not isinstance(pc, dict) or pc.get("__module__") != module:
        return None
    try:
        pickled_class = base64.b64decode(pc.get(":serialized:", ""))
    except ValueError:
        return None
    if module.encode() not in pickled_class or cls.encode() not in pickled_class or data.get("use_sde", False):
        return None
    kw = data.get("policy_kwargs", {}) or {}
    if not isinstance(kw, dict) or set(kw) - _READABLE_KWARGS or kw.get("use_sde", False):
        return None
    act = _ACTIVATIONS.get(kw["activation_fn"]) if "activation_fn" in kw else ("relu", 0.0)  # (SAC's, TD3's default)
    if act is None:
        return None
    try:
        spaces_ = [pickle.loads(base64.b64decode(data[k][":serialized:"])) for k in ("observation_space", "action_space")]
    except Exception:  # noqa: BLE001  (anything unreadable: SB3 loads it)
        return None
    from gymnasium import spaces

    obs_space, act_space = spaces_
    if not (isinstance(obs_space, spaces.Box) and len(obs_space.shape) == 1 and isinstance(act_space, spaces.Box)):
        return None
    sd = _StateDictUnpickler.load(blob)
    if sd is None:
        return None
    actor_keys = {k for k in sd if k.startswith("actor.")}
    if algo == "sac":
        layers = _linear_chain(sd, "actor.latent_pi.", act, final_activation=True)
        if layers is None or "actor.mu.weight" not in sd or "actor.mu.bias" not in sd:
            return None
        known = {k for k in actor_keys if k.startswith(("actor.latent_pi.", "actor.log_std."))} | {"actor.mu.weight", "actor.mu.bias"}
        layers = layers + [("linear", np.ascontiguousarray(sd["actor.mu.weight"].astype(np.float64).T),
                            sd["actor.mu.bias"].astype(np.float64))]
    else:  # TD3: mu = create_mlp(..., squash_output=True), its final Tanh is the squash
        layers = _linear_chain(sd, "actor.mu.", act, final_activation=False)
        known = {k for k in actor_keys if k.startswith("actor.mu.")}
    if not layers or actor_keys != known:
        return None
    n_in = layers[0][1].shape[0]
    if n_in != obs_space.shape[0] or layers[-1][1].shape[1] != act_space.shape[0]:
        return None
    return InferenceModel(path, algo, device, NumpyActor(layers, True, act_space.low, act_space.high), obs_space, act_space)

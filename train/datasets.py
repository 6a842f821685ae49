"""Rollouts of any policy as a local Minari dataset, and the transitions behaviour cloning reads from one.

    python -m train.datasets --policy implicit --episodes 20 --dataset-id chained/implicit-v0
    python -m train.datasets --policy models/dagger_direct_s0 --episodes 5 --dataset-id chained/dagger-v0 --horizon 2
    python -m train.datasets --policy fixed_time --scenario paper_rl --dataset-id chained/fixed_time_paper-v0

and in Python (``minari`` is the ``datasets`` extra)::

    import minari
    ds = minari.load_dataset("chained/implicit-v0")
    env = ds.recover_environment()            # gym.make of the same id and keywords
    for ep in ds.iterate_episodes():
        ep.observations, ep.actions, ep.rewards, ep.infos["termination_reason"]

``--policy`` is any name the comparison accepts (:func:`train.policies.resolve_policies`: a
controller of :mod:`train.registry` such as ``implicit``, ``fixed_time``, ``pd``, ``zero``; a model
folder; a bare SB3 ``.zip``); a seed group is refused (a dataset is one policy's). The dataset goes
where Minari keeps local datasets (``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``), in
Minari's HDF5 format, with:

- the env spec (``gym.make(env_id, **kwargs)`` of the rolled env, ``--scenario``'s or
  ``--env-id``'s with ``--horizon``/``--dt``), so ``recover_environment()`` rebuilds the env;
- ``actions`` as the policy returned them, float64 normalised env actions ``u / u_max`` in
  ``[-1, 1]`` (the experts' controls span 1e-3 to 1e8: float32 would round them; the dataset's
  ``action_space`` is the env's box in float64);
- every ``info`` of reset and step (``t``, ``x``, ``x_ref``, ``e``, ``u``, ``d`` as float64, and
  ``termination_reason``: the env's str, ``""`` unless the episode terminated, which Minari's HDF5
  format gives back as bytes, ``b""``); ``episode.infos[key]`` has one row per observation;
- metadata (``minari.load_dataset(id).storage.metadata``): ``chained_env`` (a JSON string: the
  policy's name, source and description, the env id and keywords, the seeds, ``dt``, ``u_max``,
  the observation names, and the scenario suite's ``SUITE_VERSION`` and ``suite_fingerprint()``,
  with the scenario's name if ``--scenario`` was given), ``algorithm_name`` (the policy).

Episode ``i`` is reset with ``seed + i`` (``--scenario``: the scenario's seeds, continued past its
end as :meth:`chained_env.scenarios.Scenario.seeds_for` does).

:func:`load_transitions` flattens a dataset into the arrays behaviour cloning reads
(:func:`train.export_expert.behaviour_clone`, ``python -m train.train --bc-dataset ID``;
:func:`train.imitation.dataset_samples` for DAgger). The project's former ``.npz`` format is no
longer read: a ``.npz`` path raises a ``ValueError`` that says how to write the Minari dataset.
"""

from __future__ import annotations

import json
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import chained_env
from chained_env.scenarios import SUITE_VERSION, get_scenarios, suite_fingerprint

from . import cli
from .policies import resolve_policies

__all__ = ["Args", "dataset_metadata", "load_transitions", "main", "write_dataset"]

#: The ``info`` keys every step records (the scalar env's; ``termination_reason`` is a str).
INFO_KEYS = ("t", "x", "x_ref", "e", "u", "d", "termination_reason")


@dataclass(frozen=True)
class Args:
    policy: str = "implicit"
    """A policy name as train.compare takes it: a controller (implicit, fixed_time, pd, zero, ...), a model folder or an SB3 .zip."""
    episodes: int = 20
    """Number of episodes (episode i is reset with seed + i)."""
    dataset_id: str = ""
    """Minari dataset id, NAMESPACE/NAME-vK (default: chained/<policy>-v0)."""
    seed: int = 0
    """Seed of the first episode (ignored with --scenario: its seeds)."""
    env_id: str = "ChainedTracking-v0"
    """Gymnasium id (ignored with --scenario)."""
    scenario: str = ""
    """A scenario of the suite (chained_env.scenarios) instead of --env-id: its env, keywords and seeds."""
    horizon: float = 0.0
    """Episode length in s (0: the env's default, 10 s)."""
    dt: float = 0.0
    """Control period in s (0: the env's default)."""
    device: str = "cpu"
    """Torch device of SB3 models."""
    force: bool = False
    """Replace a local dataset of the same id (otherwise an existing one is an error)."""
    description: str = ""
    """The dataset's description (default: one sentence naming the policy, env and episodes)."""


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _clean_info(info: dict) -> dict:
    """The step's ``info`` with one structure and dtype per key on every step (what Minari requires)."""
    out = {}
    for k in INFO_KEYS:
        v = info[k]
        out[k] = str(v) if k == "termination_reason" else np.asarray(v, dtype=np.float64)
    return out


def dataset_metadata(policy_spec, env_id: str, env_kwargs: dict, seeds: list[int], env, scenario: str = "") -> dict:
    """The ``chained_env`` block of a dataset's metadata (see the module docstring)."""
    p = env.unwrapped.params
    meta = {
        "policy": policy_spec.key or policy_spec.name,
        "policy_name": policy_spec.name,
        "policy_source": policy_spec.source,
        "policy_description": policy_spec.description,
        "env_id": env_id,
        "env_kwargs": _jsonable(env_kwargs),
        "seeds": [int(s) for s in seeds],
        "dt": float(p.dt),
        "u_max": [float(u) for u in p.u_max],
        "obs_names": list(chained_env.OBS_NAMES),
        "actions": "normalised env actions u / u_max (float64), as the policy returned them",
        "suite_version": SUITE_VERSION,
        "suite_fingerprint": suite_fingerprint(),
        "chained_env_version": cli.versions().get("chained_env", "?"),
    }
    if scenario:
        meta["scenario"] = scenario
        meta["scenario_fingerprint"] = suite_fingerprint(get_scenarios([scenario]))
    return meta


def write_dataset(policy: str, episodes: int, dataset_id: str, seed: int = 0, env_id: str = "ChainedTracking-v0",
                  env_kwargs: dict | None = None, scenario: str = "", device: str = "cpu", force: bool = False,
                  description: str = "", progress=None):
    """Roll ``policy`` (a name or path, resolved as ``train.compare`` does) for ``episodes`` episodes
    and write them as the local Minari dataset ``dataset_id``; returns the ``minari.MinariDataset``.

    :param env_kwargs: keywords of ``gym.make`` (with ``scenario``: on top of the scenario's).
    :param scenario: a suite scenario's name: its env id, keywords and seeds (``seed`` and ``env_id`` ignored).
    :param force: replace a local dataset of the same id.
    :param progress: ``callable(episodes_done)`` after each episode, or ``None``.
    """
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    if episodes < 1:
        raise ValueError(f"`episodes` must be >= 1, got {episodes}")
    specs = resolve_policies([policy], device)
    if len(specs) != 1 or specs[0].members:
        raise ValueError(f"policy {policy!r} is a seed group: a dataset is one policy's rollouts; give one model folder")
    spec = specs[0]
    env_kwargs = dict(env_kwargs or {})
    if scenario:
        sc = get_scenarios([scenario])[0]
        env_id, env_kwargs = sc.env_id, {**sc.kwargs, **env_kwargs}
        seeds = list(sc.seeds_for(episodes))
        if sc.deterministic and episodes > 1:
            seeds = seeds * episodes  # (one seed: the same episode each time)
    else:
        seeds = [seed + i for i in range(episodes)]
    if dataset_id in minari.list_local_datasets():
        if not force:
            raise ValueError(f"a local Minari dataset {dataset_id!r} exists already: --force replaces it, or choose another id")
        minari.delete_dataset(dataset_id)
    env = gym.make(env_id, **env_kwargs)
    pol = spec.make(env)
    box = env.action_space
    actions = gym.spaces.Box(box.low.astype(np.float64), box.high.astype(np.float64), box.shape, np.float64)
    buffers = []
    for i, s in enumerate(seeds):
        obs, info = env.reset(seed=int(s))
        ep: dict[str, list] = {"observations": [obs], "actions": [], "rewards": [], "terminations": [], "truncations": []}
        infos = {k: [v] for k, v in _clean_info(info).items()}
        state, start, done = None, True, False
        while not done:
            a, state = pol.predict(obs, state, np.array([start]), True)
            a = np.asarray(a, dtype=np.float64).reshape(2)
            obs, r, term, trunc, info = env.step(a)
            for k, v in zip(ep, (obs, a, float(r), bool(term), bool(trunc))):
                ep[k].append(v)
            for k, v in _clean_info(info).items():
                infos[k].append(v)
            start, done = False, bool(term or trunc)
        buffers.append(EpisodeBuffer(id=i, seed=int(s), observations=ep["observations"], actions=ep["actions"],
                                     rewards=ep["rewards"], terminations=ep["terminations"],
                                     truncations=ep["truncations"], infos=infos))
        if progress is not None:
            progress(i + 1)
    meta = dataset_metadata(spec, env_id, env_kwargs, seeds, env, scenario)
    where = f"scenario {scenario}" if scenario else env_id + (f" {env_kwargs}" if env_kwargs else "")
    with warnings.catch_warnings():  # (Minari's advice to give an e-mail, a code link and an evaluation env)
        warnings.filterwarnings("ignore", message=r"`(author_email|eval_env|code_permalink)` is set to None", category=UserWarning)
        ds = minari.create_dataset_from_buffers(
            dataset_id, buffers, env=env, action_space=actions, data_format="hdf5",
            algorithm_name=spec.key or spec.name, author="chained-env (python -m train.datasets)",
            description=description or f"{episodes} episodes of the policy {spec.key or spec.name} ({spec.description}) on {where}.",
        )
    ds.storage.update_metadata({"chained_env": json.dumps(meta)})
    env.close()
    return minari.load_dataset(dataset_id)


def _open(dataset):
    """A ``MinariDataset`` from an id (local datasets) or a dataset object; a ``.npz`` path is refused."""
    import minari

    if not isinstance(dataset, (str, Path)):
        return dataset
    text = str(dataset)
    if text.endswith(".npz"):
        raise ValueError(
            f"{text}: an .npz expert dataset (the former train.export_expert format) is no longer read; datasets are "
            "Minari datasets now: write one with `python -m train.datasets --policy implicit --episodes 20 "
            "--dataset-id chained/implicit-v0` and pass its id (chained/implicit-v0)")
    if Path(text).is_dir() and (Path(text) / "data").is_dir():  # a dataset folder given by path
        return minari.MinariDataset(Path(text) / "data")
    try:
        return minari.load_dataset(text)
    except FileNotFoundError as exc:
        raise ValueError(f"no local Minari dataset {text!r} (MINARI_DATASETS_PATH or ~/.minari/datasets); write one with "
                         f"`python -m train.datasets --policy NAME --dataset-id {text}`") from exc


def load_transitions(dataset) -> dict[str, np.ndarray]:
    """The transitions of a Minari dataset (an id, a dataset folder, or a ``MinariDataset``), flattened:

        observations       (N, 9) float32   the observation before the step
        actions            (N, 2) float64   the normalised env action
        rewards            (N,)   float64
        next_observations  (N, 9) float32
        episode_starts     (N,)   bool      true at the first step of each episode
        terminated, truncated (N,) bool

    and ``metadata``, the dataset's ``chained_env`` metadata as a dict ({} if it has none)."""
    ds = _open(dataset)
    cols: dict[str, list] = {k: [] for k in ("observations", "actions", "rewards", "next_observations",
                                             "episode_starts", "terminated", "truncated")}
    for ep in ds.iterate_episodes():
        obs = np.asarray(ep.observations)
        n = len(ep.actions)
        starts = np.zeros(n, bool)
        starts[0] = True
        for k, v in zip(cols, (obs[:-1], ep.actions, ep.rewards, obs[1:], starts, ep.terminations, ep.truncations)):
            cols[k].append(np.asarray(v))
    if not cols["actions"]:
        raise ValueError(f"Minari dataset {ds.spec.dataset_id!r} has no episodes")
    out = {k: np.concatenate(v) for k, v in cols.items()}
    out["observations"] = out["observations"].astype(np.float32)
    out["next_observations"] = out["next_observations"].astype(np.float32)
    out["actions"] = out["actions"].astype(np.float64)
    out["episode_starts"] = out["episode_starts"].astype(bool)
    meta = ds.storage.metadata.get("chained_env")
    out["metadata"] = json.loads(meta) if isinstance(meta, str) else {}
    return out


def main(argv: list[str] | None = None):
    args = cli.parse_args(argv, Args, prog="python -m train.datasets", description=__doc__.split("\n")[0])
    kwargs: dict[str, Any] = {}
    if args.horizon:
        kwargs["horizon"] = args.horizon
    if args.dt:
        kwargs["dt"] = args.dt
    dataset_id = args.dataset_id or f"chained/{Path(args.policy).name}-v0"
    tty = sys.stderr.isatty()

    def progress(k: int) -> None:
        if tty:
            print(f"\r[datasets] {k}/{args.episodes} episodes", end="", file=sys.stderr, flush=True)

    ds = write_dataset(args.policy, args.episodes, dataset_id, args.seed, args.env_id, kwargs, args.scenario,
                       args.device, args.force, args.description, progress)
    if tty:
        print(file=sys.stderr)
    print(f"[datasets] {ds.total_episodes} episodes, {ds.total_steps} steps of {args.policy} -> Minari dataset "
          f"{dataset_id!r} in {Path(ds.storage.data_path).parent}")
    print(f"[datasets] load it: minari.load_dataset({dataset_id!r}); env: .recover_environment()")
    return ds


if __name__ == "__main__":
    main()

"""Offline pretraining of N CQL agents as one jitted, vmapped program.

An epoch is ``jit(vmap(agent_epoch))``: each agent runs `steps` CQL updates in a `lax.scan`,
sampling its own batches from the on-device dataset. The output layout (`save_ensemble`) is
what fine-tuning loads: stacked member parameters ``[N, ...]``.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from upq_jax import pytree
from upq_jax.agents import cql
from upq_jax.agents.ensemble import deterministic_ensemble_action
from upq_jax.checkpoint import load_params, save_params, to_float16, to_float32
from upq_jax.data.dataset import Dataset, sample
from upq_jax.data.policies import file_sha256
from upq_jax.networks import AgentSpec
from upq_jax.training.evaluate import rollout_returns
from upq_jax.training.sharding import shard_runs


def init_agents(key: jax.Array, config: cql.CQLConfig, n_agents: int) -> cql.CQLState:
    """N independently seeded agents, stacked on axis 0."""
    return jax.vmap(cql.init, in_axes=(0, None))(jax.random.split(key, n_agents), config)


def make_epoch_fn(steps: int, batch_size: int, mesh=None, unroll: int | None = None):
    """jitted ``(states [N], keys [N], dataset, hparams) -> (states, mean metrics [N])``; with a
    `mesh` (see `upq_jax.training.sharding`) the agents are split over its devices. `unroll` is the
    scan's unroll factor, a speed knob; None picks 4 on a GPU and 1 elsewhere (shorter compiles;
    docs/performance.md has the measurements)."""
    if unroll is None:
        unroll = 4 if jax.default_backend() == "gpu" else 1

    def agent_epoch(state, key, dataset: Dataset, hparams: cql.CQLHParams):
        def body(st, k):
            k_batch, k_update = jax.random.split(k)
            return cql.update(st, sample(dataset, k_batch, batch_size), k_update, hparams)

        state, metrics = jax.lax.scan(body, state, jax.random.split(key, steps), unroll=unroll)
        return state, jax.tree.map(jnp.mean, metrics)

    fn = jax.vmap(agent_epoch, in_axes=(0, 0, None, None))
    if mesh is not None:
        fn = shard_runs(fn, mesh, (True, True, False, False), n_out=2)
    return jax.jit(fn)


OBS_STD_EPS = 1e-3
"""added to the observations' std for `obs_normalization` (CORL's)"""


def obs_normalization(dataset: Dataset, spec: AgentSpec) -> AgentSpec:
    """`spec` with the dataset's observation mean and std (+ `OBS_STD_EPS`) as its normalisation
    (`AgentSpec.obs_mean` / `obs_std`: `PretrainConfig.normalize_obs`)."""
    obs = np.asarray(dataset.transitions.obs, np.float64)
    return dataclasses.replace(spec, obs_mean=tuple(obs.mean(axis=0)), obs_std=tuple(obs.std(axis=0) + OBS_STD_EPS))


def q_bound(rewards, gamma: float, limit: float) -> float:
    """``limit x max(1, max|r|) / (1 - gamma)``: no policy's discounted return on rewards bounded
    by max|r| is larger in magnitude than max|r| / (1 - gamma), so neither is a consistent Q's
    mean on the data (the floor of 1 keeps the bound clear of a fresh critic's outputs on
    near-zero rewards); inf when `limit` is 0 (no bound)."""
    if limit == 0:
        return float("inf")
    return limit * max(1.0, float(np.max(np.abs(np.asarray(rewards))))) / (1.0 - float(gamma))


def diverging_agent(q_data, bound: float) -> int | None:
    """The first agent whose mean Q on the data ``q_data [N]`` is beyond +-`bound`, else None."""
    beyond = np.flatnonzero(np.abs(np.asarray(q_data, dtype=np.float64)) > bound)
    return int(beyond[0]) if beyond.size else None


@functools.lru_cache(maxsize=32)
def make_eval_fn(env, spec: AgentSpec, num_episodes: int):
    """jitted ``(actor [N, ...], key) -> (agent returns [N, E], ensemble returns [E])``.

    Deterministic policies: tanh(mu_i) for each agent, tanh(mu_E) for the ensemble (Eq. 2).
    All (N + 1) E episodes step together in one batched env (one host callback per step). It
    runs where its inputs are: put on the host CPU (`evaluate.on_host`), it runs there.
    """

    def evaluate(actor, key):
        n, e = jax.tree.leaves(actor)[0].shape[0], num_episodes
        k_agents, k_ens = jax.random.split(key)
        per_agent = jax.vmap(lambda k: env.reset(k, e))(jax.random.split(k_agents, n))  # [N, E, ...]
        start = pytree.concat(jax.tree.map(lambda x: x.reshape((n * e,) + x.shape[2:]), per_agent),
                              env.reset(k_ens, e))

        def act(actor, obs):  # obs [(N + 1) E, O]: agent i's E envs, then the ensemble's
            mu = jax.vmap(lambda p, o: spec.actor_apply(p, o)[0])(actor, obs[: n * e].reshape(n, e, -1))
            ens = deterministic_ensemble_action(spec.actor_apply, actor, obs[n * e :])
            return jnp.concatenate([jnp.tanh(mu).reshape(n * e, -1), ens])

        ret, _ = rollout_returns(env, act, actor, start)
        return ret[: n * e].reshape(n, e), ret[n * e :]

    return jax.jit(evaluate)


def save_ensemble(path: str | Path, states: cql.CQLState, meta: dict) -> Path:
    """Write the N agents' actor, critic, target critic and temperature (stacked) to one file;
    its metadata keeps the floor of the log std they were trained with (`log_std_min`; the
    fine-tuning's actor has its own, `load_ensemble`'s spec the default)."""
    spec = states.config.spec
    params = {
        "actor": states.actor,
        "critic": states.critic,
        "target_critic": states.target_critic,
        "log_alpha": states.log_alpha,
    }
    meta = {**meta, "obs_dim": spec.obs_dim, "action_dim": spec.action_dim,
            "hidden": list(spec.hidden), "n_members": int(states.log_alpha.shape[0]),
            "log_std_min": spec.log_std_min}
    if spec.obs_mean is not None:  # what the networks were trained to see (`AgentSpec.normalize`)
        meta |= {"obs_mean": list(spec.obs_mean), "obs_std": list(spec.obs_std)}
    return save_params(path, params, meta)


def load_ensemble(path: str | Path) -> tuple[AgentSpec, dict, dict]:
    """(spec, stacked params {actor, critic, target_critic, log_alpha}, metadata). A file
    written by `drop_target_critics` gives copies of its critics as the target critics."""
    params, meta = load_params(path)
    params = to_float32(params)  # a float16 copy (`drop_target_critics(half=True)`) fine-tunes in float32
    missing = {"actor", "critic", "log_alpha"} - set(params)
    if missing:
        raise ValueError(f"{path}: not a pretrained ensemble (missing {sorted(missing)})")
    if "target_critic" not in params:
        params["target_critic"] = jax.tree.map(lambda x: x.copy(), params["critic"])
    spec = AgentSpec(int(meta["obs_dim"]), int(meta["action_dim"]), tuple(meta["hidden"]),
                     obs_mean=meta.get("obs_mean"), obs_std=meta.get("obs_std"))
    return spec, jax.tree.map(jnp.asarray, params), meta


def check_ensemble_dims(path: str | Path, spec: AgentSpec, env, name: str) -> None:
    """Refuse an ensemble (`load_ensemble`'s spec) whose observation and action sizes are not
    those of `env` (named `name` in the one-line error)."""
    if (spec.obs_dim, spec.action_dim) != (env.obs_dim, env.action_dim):
        raise ValueError(f"{path}: ensemble dims ({spec.obs_dim}, {spec.action_dim}) do not match "
                         f"{name} ({env.obs_dim}, {env.action_dim})")


def load_members(path: str | Path, env, name: str) -> tuple[AgentSpec, dict, int]:
    """An ensemble file to fine-tune on `env`: (`load_ensemble`'s spec and stacked params, the
    number of members), its observation and action sizes checked (`check_ensemble_dims`)."""
    spec, params, _ = load_ensemble(path)
    check_ensemble_dims(path, spec, env, name)
    return spec, params, int(params["log_alpha"].shape[0])


def drop_target_critics(path: str | Path, out: str | Path | None = None, half: bool = False) -> Path:
    """Rewrite an ensemble file (in place, atomically, or to `out`) without its target critics,
    40% of it: fine-tuning starts its target critics as copies of the critics (Off2OnRL), so
    such a file fine-tunes exactly as the full one does. half: store the parameters as float16
    (half the size again; each value rounded to within 2^-11 of itself, or 2^-25 below 2^-14), in
    the packed form (`upq_jax.checkpoint.save_params`: 13% smaller again), as the shipped ensembles
    are (`upq_jax.pipeline.ensembles`); the metadata keeps the source file's sha256."""
    path = Path(path)
    params, meta = load_params(path)
    params.pop("target_critic", None)
    meta = {**meta, "target_critic": "left out (fine-tuning starts from copies of the critics)"}
    if half:
        params = to_float16(params, str(path))
        meta |= {"dtype": "float16", "source_sha256": file_sha256(path)}
    return save_params(out or path, params, meta, packed=half)

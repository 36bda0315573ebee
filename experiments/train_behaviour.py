"""Train the behaviour policies of the generated datasets with SAC as D4RL did (rlkit's SAC), on a GPU.

rlkit's settings: one env, epochs of 1000 env steps (fresh episodes each epoch, the last one cut)
then 1000 gradient steps, batch 256, 2 x 256 networks, lr 3e-4, gamma 0.99, tau 5e-3, automatic
temperature, uniform replay over everything collected. `--seeds` runs train as one vmapped program.

Default mode (medium and medium-replay): train for D4RL's medium-replay size N (halfcheetah 202k,
hopper 402k, walker2d 302k env steps); then, as docs/datasets.md states:
  seed          = the run whose replay buffer (all N steps) has the per-episode return mean
                  closest to D4RL's medium-replay mean;
  medium-replay = that run's whole buffer, kept as a replay record (float16 actions and episode
                  starts; `upq_jax.data.replay_record`) -> <env>-replay.npz;
  medium        = of that run's actor snapshots at steps in [N/2, N], the one whose return over
                  `--medium-episodes` episodes sampled as the data are (stochastic) is closest to
                  D4RL's medium mean -> <env>-medium.msgpack.
`--expert` mode trains for `--steps` env steps and writes the snapshot with the best sampled
return over `--final-episodes` episodes (of the `--expert-candidates` best by their training-time
evaluation) -> <env>-expert.msgpack.

    python experiments/train_behaviour.py --env hopper --out upq_jax/assets/policies --log hopper.jsonl

Progress (env steps, returns, ETA) is printed as JSON lines, and written to --log.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from upq_jax import pytree
from upq_jax.agents import sac
from upq_jax.checkpoint import write_atomic
from upq_jax.data import episode_returns_from_rows
from upq_jax.data.policies import policy_dir, save_policy
from upq_jax.data.replay_record import from_stream, save_record
from upq_jax.distributions import tanh_gaussian_sample
from upq_jax.envs import D4RL_RETURN_MEANS, ENV_NAMES, REPLAY_SIZES, make_env, normalized_score
from upq_jax.networks import AgentSpec
from upq_jax.replay import density
from upq_jax.training import finetune as F
from upq_jax.training.evaluate import many_episode_returns, rollout_init, rollout_tally
from upq_jax.types import Transition


def empty_offline(obs_dim: int, action_dim: int) -> Transition:
    z = lambda *s: jnp.zeros(s, jnp.float32)  # noqa: E731
    return Transition(z(0, obs_dim), z(0, action_dim), z(0), z(0, obs_dim), jnp.zeros(0, bool), jnp.zeros(0, bool))


def deterministic_returns(env, spec, episodes: int):
    """jit((actors [R, ...], key) -> returns [R, E]) of tanh(mu) (training-time progress)."""
    act = lambda p, obs: jnp.tanh(spec.actor_apply(p, obs)[0])  # noqa: E731

    @jax.jit
    def ev(actors, key):
        r = jax.tree.leaves(actors)[0].shape[0]
        return many_episode_returns(env, act, actors, jax.random.split(key, r), episodes)

    return ev


def sampled_returns(env, spec, episodes: int):
    """jit((actors [K, ...], key) -> returns [K, E]): each episode from its reset to its end with
    actions sampled from tanh(N(mu, std)), as the datasets are generated."""

    def one(actor, key):
        k_reset, k_act = jax.random.split(key)

        def body(carry, t):
            mu, log_std = spec.actor_apply(actor, carry[0].obs)
            action, _ = tanh_gaussian_sample(jax.random.fold_in(k_act, t), mu, jnp.exp(log_std))
            return rollout_tally(carry, *env.step(carry[0], action)), None

        carry = rollout_init(env.reset(k_reset, episodes))
        carry, _ = jax.lax.scan(body, carry, jnp.arange(env.max_episode_steps))
        return carry[1]

    def run(actors, key):
        return jax.vmap(one)(actors, jax.random.split(key, jax.tree.leaves(actors)[0].shape[0]))

    return jax.jit(run)


class Log:
    """JSON lines to stdout and (atomically rewritten) to a file."""

    def __init__(self, path: Path | None):
        self.path, self.lines = path, []

    def __call__(self, row: dict) -> None:
        line = json.dumps(row)
        print(line, flush=True)
        self.lines.append(line + "\n")
        if self.path is not None:
            write_atomic(self.path, "".join(self.lines))


def train(env_name: str, args, log: Log) -> dict:
    """R seeds of rlkit-style SAC for args.steps env steps; returns the host copies of what the
    selection needs: snapshots [(steps, actors [R, ...])], the ring [R, N] and each step's prior state."""
    env = make_env(env_name, "mujoco")
    spec = AgentSpec(env.obs_dim, env.action_dim, tuple(args.hidden))
    loop = F.LoopConfig(env_steps=args.epoch_steps, updates=args.epoch_steps, batch_size=args.batch,
                        sampling="online", reset_each_epoch=True, quantize_actions=True, record_starts=True)
    epochs = -(-args.steps // args.epoch_steps)
    offline = empty_offline(env.obs_dim, env.action_dim)
    run_keys = jax.random.split(jax.random.key(args.seed), args.seeds)
    states = pytree.stack([
        pytree.index(F.init_runs(k[None], sac.init(jax.random.fold_in(k, 1), spec), offline, env, loop,
                                 capacity=epochs * args.epoch_steps), 0)
        for k in run_keys
    ])
    hp = pytree.stack([F.FinetuneHParams(sac.hparams(env.action_dim, actor_lr=args.lr, critic_lr=args.lr,
                                                     alpha_lr=args.lr), density.DensityHParams.create())] * args.seeds)
    epoch_fn = F.make_epoch_fn(env, loop)
    ev = deterministic_returns(env, spec, args.eval_episodes)
    actors = lambda st: jax.tree.map(lambda x: np.asarray(x[:, 0]), st.agent.actor)  # noqa: E731  [R, ...]
    snapshots, qpos, qvel, evals = [], [], [], []
    t0 = time.perf_counter()
    for epoch in range(1, epochs + 1):
        states, m = epoch_fn(states, hp, offline, 1)
        q, v = m["starts"]  # [R, T, 1, ...]
        qpos.append(np.asarray(q)[:, :, 0])
        qvel.append(np.asarray(v)[:, :, 0])
        steps = epoch * args.epoch_steps
        if epoch % args.snapshot_every == 0 or epoch == epochs:
            if args.expert or steps >= args.steps // 2:
                snapshots.append((steps, actors(states)))
        if epoch % args.eval_every == 0 or epoch == epochs:
            ret = np.asarray(ev(actors(states), jax.random.fold_in(jax.random.key(7), epoch)))
            wall = time.perf_counter() - t0
            row = {"env": env_name, "epoch": epoch, "env_steps": steps, "wall_s": round(wall, 1),
                   "eta_s": round(wall / epoch * (epochs - epoch), 1), "return": ret.mean(1).round(1).tolist(),
                   "score": normalized_score(env_name, ret.mean(1)).round(1).tolist(),
                   "alpha": np.asarray(m["alpha"]).round(4).tolist()}
            evals.append({**row, "snapshot": len(snapshots) - 1 if snapshots and snapshots[-1][0] == steps else None})
            log(row)
    cut = lambda x: x[:, : args.steps]  # noqa: E731
    return {"env": env, "spec": spec, "snapshots": snapshots, "evals": evals, "wall_s": time.perf_counter() - t0,
            "ring": jax.tree.map(lambda x: cut(np.asarray(x)), states.replay.online),
            "qpos": cut(np.concatenate(qpos, axis=1)), "qvel": cut(np.concatenate(qvel, axis=1))}


def run_meta(args, spec) -> dict:
    # "seed" (where a file names one) is the run's index among `seeds` runs drawn from key `--seed`
    return {"algorithm": "SAC (rlkit settings)", "sac_hidden": list(spec.hidden), "seeds": args.seeds,
            "seed_base": args.seed,
            "batch": args.batch, "lr": args.lr, "env_steps_per_epoch": args.epoch_steps,
            "updates_per_epoch": args.epoch_steps, "device": jax.devices()[0].device_kind}


def select_medium(env_name: str, res: dict, args, out: Path, log: Log) -> dict:
    """Pick the seed by its buffer's return, then the medium snapshot by its sampled return; write
    <env>-replay.npz and <env>-medium.msgpack (rule: the module docstring)."""
    ring, spec = res["ring"], res["spec"]
    buffer_means = [float(episode_returns_from_rows(ring.reward[r], ring.terminated[r],
                                                    ring.truncated[r] & ~ring.terminated[r]).mean())
                    for r in range(args.seeds)]
    want_mr, want_m = D4RL_RETURN_MEANS[f"{env_name}-medium-replay"], D4RL_RETURN_MEANS[f"{env_name}-medium"]
    seed = int(np.argmin([abs(b - want_mr) for b in buffer_means]))
    take = lambda tree: jax.tree.map(lambda x: x[seed], tree)  # noqa: E731
    sample = sampled_returns(res["env"], spec, args.medium_episodes)
    cands = pytree.stack([take(a) for _, a in res["snapshots"]])
    ret = np.asarray(sample(cands, jax.random.key(11)))  # [K, E]
    k = int(np.argmin(np.abs(ret.mean(1) - want_m)))
    steps = res["snapshots"][k][0]
    common = run_meta(args, spec)
    record = from_stream(env_name, take(ring.action), take(ring.obs), take(ring.reward), take(ring.terminated),
                         take(ring.truncated), take(res["qpos"]), take(res["qvel"]),
                         {**common, "seed": seed, "env_steps": args.steps, "buffer_return_mean": buffer_means[seed]},
                         res["env"].max_episode_steps)
    save_record(out / f"{env_name}-replay.npz", record)
    save_policy(out, env_name, "medium", spec, take(res["snapshots"][k][1]),
                {**common, "seed": seed, "env_steps": steps, "eval_return": float(ret[k].mean()),
                 "eval_return_std": float(ret[k].std()), "eval_episodes": args.medium_episodes,
                 "eval_sampling": "stochastic"})
    summary = {"env": env_name, "buffer_return_means": buffer_means, "d4rl_medium_replay": want_mr, "seed": seed,
               "seed_base": args.seed,
               "candidates": [{"env_steps": s, "sampled_return": float(r.mean())}
                              for (s, _), r in zip(res["snapshots"], ret, strict=True)],
               "d4rl_medium": want_m, "medium_steps": steps, "medium_return": float(ret[k].mean()),
               "episodes_in_buffer": int(len(record.starts)), "wall_s": round(res["wall_s"], 1)}
    log({"summary": summary})
    return summary


def select_expert(env_name: str, res: dict, args, out: Path, log: Log) -> dict:
    """The snapshot with the best sampled return among the best by training-time evaluation."""
    rows = [r for r in res["evals"] if r["snapshot"] is not None]
    best = sorted(((max(r["return"]), r["snapshot"], int(np.argmax(r["return"]))) for r in rows),
                  reverse=True)[: args.expert_candidates]
    cands = pytree.stack([jax.tree.map(lambda x, i=i: x[i], res["snapshots"][k][1]) for _, k, i in best])
    ret = np.asarray(sampled_returns(res["env"], res["spec"], args.final_episodes)(cands, jax.random.key(12)))
    j = int(np.argmax(ret.mean(1)))
    _, k, i = best[j]
    steps = res["snapshots"][k][0]
    save_policy(out, env_name, "expert", res["spec"], jax.tree.map(lambda x: x[j], cands),
                {**run_meta(args, res["spec"]), "seed": i, "env_steps": steps, "eval_return": float(ret[j].mean()),
                 "eval_return_std": float(ret[j].std()), "eval_episodes": args.final_episodes,
                 "eval_sampling": "stochastic"})
    summary = {"env": env_name, "expert_steps": steps, "expert_return": float(ret[j].mean()),
               "expert_score": float(normalized_score(env_name, ret[j].mean())), "wall_s": round(res["wall_s"], 1)}
    log({"summary": summary})
    return summary


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", choices=ENV_NAMES, required=True)
    p.add_argument("--steps", type=int, default=None,
                   help="env steps to train (default: D4RL's medium-replay size; required with --expert)")
    p.add_argument("--expert", action="store_true", help="select and write the expert policy instead")
    p.add_argument("--seeds", type=int, default=4, help="SAC runs trained together (vmapped)")
    p.add_argument("--epoch-steps", type=int, default=1000, help="env steps (and then updates) per epoch")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--snapshot-every", type=int, default=10, help="epochs between actor snapshots")
    p.add_argument("--eval-every", type=int, default=10, help="epochs between progress evaluations")
    p.add_argument("--eval-episodes", type=int, default=5, help="deterministic episodes per progress evaluation")
    p.add_argument("--medium-episodes", type=int, default=20, help="sampled episodes per medium candidate")
    p.add_argument("--final-episodes", type=int, default=20, help="sampled episodes per expert candidate")
    p.add_argument("--expert-candidates", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="policy folder (default: the package's)")
    p.add_argument("--log", type=Path, default=None, help="JSON-lines log of the progress and the selection")
    args = p.parse_args(argv)
    if args.steps is None and args.expert:
        p.error("--expert needs --steps (e.g. 1000000)")
    args.steps = args.steps or REPLAY_SIZES[args.env]
    for name in ("steps", "seeds", "epoch_steps", "batch", "snapshot_every", "eval_every", "eval_episodes",
                 "medium_episodes", "final_episodes", "expert_candidates"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    return args


def main(argv=None) -> int:
    args = parse(argv)
    out = args.out or policy_dir()
    log = Log(args.log)
    res = train(args.env, args, log)
    (select_expert if args.expert else select_medium)(args.env, res, args, out, log)
    return 0


if __name__ == "__main__":
    sys.exit(main())

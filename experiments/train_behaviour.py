"""Train the behaviour policies of the generated datasets with SAC (D4RL's recipe), on a GPU.

For each environment: R seeds of twin-Q SAC (vmapped, one program) on the C MuJoCo backend with
E parallel envs; actor snapshots along the way. Afterwards, per environment:
  medium  = the first snapshot whose evaluation reaches `--medium-score` (D4RL normalised;
            ~1/3 of expert), from the seed that got there first;
  replay  = that seed's snapshots from the start up to the medium point (the medium-replay recipe);
  expert  = the best-evaluated snapshot of any seed (re-evaluated on more episodes).
Policies are written with `upq_jax.data.policies.save_policy` into --out (default: the package's
policy folder) and a log (JSON lines) of every evaluation next to them.

    python experiments/train_behaviour.py --env hopper --minutes 8

--expert-only trains for the expert alone (a longer run; the committed medium and replay
policies, and so the datasets made from them, stay as they are) and writes only
<env>-expert.msgpack. During the run the best-evaluated snapshot so far is kept in
--out/running/ (rewritten whole at each improvement), so a run cut short still leaves one.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from upq_jax import pytree
from upq_jax.agents import sac
from upq_jax.envs import ENV_NAMES, make_env, normalized_score
from upq_jax.networks import AgentSpec
from upq_jax.replay import density
from upq_jax.training import finetune as F
from upq_jax.training.evaluate import many_episode_returns
from upq_jax.types import Transition


def empty_offline(obs_dim: int, action_dim: int) -> Transition:
    z = lambda *s: jnp.zeros(s, jnp.float32)
    return Transition(z(0, obs_dim), z(0, action_dim), z(0), z(0, obs_dim), jnp.zeros(0, bool), jnp.zeros(0, bool))


def evaluate_fn(env, spec, episodes):
    act = lambda p, obs: jnp.tanh(spec.actor_apply(p, obs)[0])

    @jax.jit
    def ev(actors, key):  # actors [R, ...] (no member axis)
        r = jax.tree.leaves(actors)[0].shape[0]
        return many_episode_returns(env, act, actors, jax.random.split(key, r), episodes)

    return ev


def train(env_name: str, args) -> dict:
    env = make_env(env_name, "mujoco", nthread=args.nthread)
    spec = AgentSpec(env.obs_dim, env.action_dim, tuple(args.hidden))
    loop = F.LoopConfig(env_steps=args.env_steps, updates=args.updates, batch_size=args.batch,
                        sampling="online", num_envs=args.num_envs)
    r = args.seeds
    keys = jax.random.split(jax.random.key(args.seed), r)
    agents = [sac.init(k, spec) for k in keys]
    offline = empty_offline(env.obs_dim, env.action_dim)
    capacity = args.capacity
    states = pytree.stack([
        pytree.index(F.init_runs(k[None], a, offline, env, loop, capacity), 0)
        for k, a in zip(jax.random.split(jax.random.key(args.seed + 1), r), agents, strict=True)
    ])
    hp = pytree.stack([F.FinetuneHParams(sac.hparams(env.action_dim, actor_lr=args.lr, critic_lr=args.lr,
                                                     alpha_lr=args.lr), density.DensityHParams.create())] * r)
    epoch_fn = F.make_epoch_fn(env, loop)
    ev = evaluate_fn(env, spec, args.eval_episodes)
    actors = lambda st: jax.tree.map(lambda x: x[:, 0], st.agent.actor)  # [R, ...]

    snapshots = [(0, jax.tree.map(np.asarray, actors(states)))]  # (env steps per seed, actors [R])
    log, t0, epoch, best = [], time.perf_counter(), 0, -np.inf
    budget = args.minutes * 60.0
    per_epoch = args.env_steps * args.num_envs
    while time.perf_counter() - t0 < budget and (epoch + 1) * per_epoch <= args.max_env_steps:
        states, m = epoch_fn(states, hp, offline, 1)
        epoch += 1
        steps = epoch * per_epoch
        if epoch % args.snapshot_every == 0:
            snapshots.append((steps, jax.tree.map(np.asarray, actors(states))))
        if epoch % args.eval_every == 0:
            ret = np.asarray(ev(actors(states), jax.random.fold_in(jax.random.key(7), epoch)))
            row = {"env": env_name, "epoch": epoch, "env_steps": steps, "wall_s": time.perf_counter() - t0,
                   "return": ret.mean(1).tolist(), "score": normalized_score(env_name, ret.mean(1)).tolist(),
                   "critic_loss": np.asarray(m["critic_loss"]).tolist(), "alpha": np.asarray(m["alpha"]).tolist(),
                   "snapshot": len(snapshots) - 1 if epoch % args.snapshot_every == 0 else None}
            log.append(row)
            print(json.dumps(row), flush=True)
            if args.expert_only and row["snapshot"] is not None and max(row["return"]) > best:
                best, i = max(row["return"]), int(np.argmax(row["return"]))
                save_running_best(args, env_name, spec, jax.tree.map(lambda x: x[i], snapshots[-1][1]), steps, best, i)
    return {"env": env_name, "spec": spec, "log": log, "snapshots": snapshots, "ev": ev,
            "epochs": epoch, "wall_s": time.perf_counter() - t0}


def save_running_best(args, env_name, spec, actor, steps, ret, seed) -> None:
    from upq_jax.data.policies import policy_dir, save_policy

    save_policy((args.out or policy_dir()) / "running", env_name, "expert", spec, actor,
                {"env_steps": int(steps), "eval_return": float(ret), "eval_episodes": args.eval_episodes,
                 "seed": seed, "note": "best training-time evaluation so far (not re-evaluated)"})


def _common_meta(spec, args) -> dict:
    return {"sac_hidden": list(spec.hidden), "seeds": args.seeds, "num_envs": args.num_envs,
            "updates_per_epoch": args.updates, "env_steps_per_epoch": args.env_steps * args.num_envs,
            "batch": args.batch, "device": jax.devices()[0].device_kind}


def select_expert(snaps: list, by_snapshot: list[dict], args, ev_more) -> tuple[int, int, np.ndarray]:
    """(snapshot, seed, returns [final_episodes]) of the best of the top `expert_candidates`
    snapshots (by their training-time evaluation rows `by_snapshot`), re-evaluated on more episodes."""
    cands = sorted(((max(rw["return"]), rw["snapshot"], int(np.argmax(rw["return"]))) for rw in by_snapshot),
                   reverse=True)[: args.expert_candidates]
    best = None
    for _, k, i in cands:
        ret = np.asarray(ev_more(jax.tree.map(lambda x: x[i][None], snaps[k][1]), jax.random.key(11)))[0]
        if best is None or ret.mean() > best[2].mean():
            best = (k, i, ret)
    return best


def select_and_save(res: dict, args, out: Path) -> dict:
    from upq_jax.data.policies import save_policy

    env_name, spec, log, snaps = res["env"], res["spec"], res["log"], res["snapshots"]
    ev_more = evaluate_fn(make_env(env_name, "mujoco", nthread=args.nthread), spec, args.final_episodes)
    take = lambda k, i: jax.tree.map(lambda x: x[i], snaps[k][1])
    common = _common_meta(spec, args)
    by_snapshot = [row for row in log if row["snapshot"] is not None]
    k_exp, i_exp, ret_exp = select_expert(snaps, by_snapshot, args, ev_more)
    expert_meta = {**common, "env_steps": snaps[k_exp][0], "eval_return": float(ret_exp.mean()),
                   "eval_return_std": float(ret_exp.std()), "seed": i_exp}
    expert = {"expert_return": float(ret_exp.mean()), "expert_steps": snaps[k_exp][0],
              "expert_score": float(normalized_score(env_name, ret_exp.mean())),
              "epochs": res["epochs"], "wall_s": res["wall_s"]}
    if args.expert_only:
        save_policy(out, env_name, "expert", spec, take(k_exp, i_exp), expert_meta)
        summary = {"env": env_name, **expert}
        print(json.dumps(summary), flush=True)
        return summary
    # medium: first (snapshot, seed) reaching the target score
    medium = None
    for row in by_snapshot:
        ok = [i for i, s in enumerate(row["score"]) if s >= args.medium_score]
        if ok:
            medium = (row["snapshot"], ok[0], row)
            break
    if medium is None:  # never reached: the best snapshot so far stands in (reported)
        row = max(by_snapshot, key=lambda rw: max(rw["score"]))
        medium = (row["snapshot"], int(np.argmax(row["score"])), row)
    k_med, seed, row_med = medium
    ret_med = np.asarray(ev_more(jax.tree.map(lambda x: x[None], take(k_med, seed)), jax.random.key(12)))[0]
    replay_ks = [k for k in range(k_med + 1)]
    if len(replay_ks) > args.replay_snapshots:
        replay_ks = sorted(set(np.linspace(0, k_med, args.replay_snapshots).round().astype(int).tolist()))
    save_policy(out, env_name, "medium", spec, take(k_med, seed),
                {**common, "env_steps": snaps[k_med][0], "eval_return": float(ret_med.mean()),
                 "eval_return_std": float(ret_med.std()), "seed": seed})
    save_policy(out, env_name, "expert", spec, take(k_exp, i_exp), expert_meta)
    stacked = pytree.stack([take(k, seed) for k in replay_ks])
    save_policy(out, env_name, "replay", spec, stacked,
                {**common, "snapshot_steps": [snaps[k][0] for k in replay_ks], "final_steps": snaps[k_med][0],
                 "seed": seed})
    summary = {"env": env_name, "medium_return": float(ret_med.mean()), "medium_steps": snaps[k_med][0],
               "replay_snapshots": len(replay_ks), **expert,
               "medium_score": float(normalized_score(env_name, ret_med.mean()))}
    print(json.dumps(summary), flush=True)
    return summary


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", choices=ENV_NAMES, required=True)
    p.add_argument("--minutes", type=float, default=8.0, help="wall-clock training budget")
    p.add_argument("--max-env-steps", type=int, default=3_000_000)
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--env-steps", type=int, default=250, help="steps of the E envs per epoch")
    p.add_argument("--updates", type=int, default=1000, help="SAC updates per epoch")
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--capacity", type=int, default=1_000_000)
    p.add_argument("--nthread", type=int, default=4)
    p.add_argument("--eval-every", type=int, default=5)
    p.add_argument("--snapshot-every", type=int, default=5)
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--final-episodes", type=int, default=10)
    p.add_argument("--expert-candidates", type=int, default=3)
    p.add_argument("--medium-score", type=float, default=100.0 / 3.0)
    p.add_argument("--replay-snapshots", type=int, default=25)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--expert-only", action="store_true",
                   help="select and write the expert alone (medium and replay policies untouched)")
    p.add_argument("--out", type=Path, default=None, help="policy folder (default: the package's)")
    p.add_argument("--log", type=Path, default=None, help="JSON-lines log of every evaluation")
    args = p.parse_args()
    from upq_jax.data.policies import policy_dir

    out = args.out or policy_dir()
    res = train(args.env, args)
    summary = select_and_save(res, args, out)
    if args.log:
        args.log.parent.mkdir(parents=True, exist_ok=True)
        with open(args.log, "w") as f:
            for row in res["log"]:
                f.write(json.dumps(row) + "\n")
            f.write(json.dumps({"summary": summary}) + "\n")


if __name__ == "__main__":
    main()

"""Whole updates against numpy: one `upq.update` (UPQ / Off2OnRL, both target modes), one plain
SAC step (N = 1) and one `cql.update` (warm start, Q phase, s'-scored next actions with the
stochastic backup, Lagrange), each compared with the float64 references of `npref` fed the same
random draws (recomputed from the update's keys): the metrics, every parameter after its Adam
step, the Adam moments and the soft-updated target critic.

The states are not fresh: parameters of order one (so |mu| ~ 1, Q values of order one and
every gradient well above float32 rounding), target critics apart from the critics, and Adam
moments of a few earlier steps, so that a step depends on the gradient's size, not only its sign.
"""

import jax
import jax.numpy as jnp
import npref
import numpy as np
import pytest

from upq_jax.agents import cql, sac, upq
from upq_jax.networks import AgentSpec
from upq_jax.types import Transition

SPEC = AgentSpec(5, 3, (8, 8))
B, K = 16, 3


def f32(x):
    return jnp.asarray(np.asarray(x, np.float32))


def blank(init_fn, config):
    """The state `init_fn(key, config)` would build, zero-filled (no JAX program runs)."""
    shapes = jax.eval_shape(lambda k: init_fn(k, config), jax.random.key(0))
    return jax.tree.map(lambda x: jnp.asarray(np.zeros(x.shape, x.dtype)), shapes)


def spread(tree, rng, scale):
    """Every leaf replaced by N(0, scale^2) draws (numpy: setting up runs no JAX program)."""
    return jax.tree.map(lambda x: f32(rng.normal(0.0, scale, x.shape)), tree)


def shift_log_std(actor, shift):
    """Lower the log-std half of the actor's output bias (keeps most log-stds inside their clip)."""
    out = sorted(actor["MLP_0"], key=lambda n: int(n.split("_")[-1]))[-1]
    bias = np.array(actor["MLP_0"][out]["bias"])
    bias[..., bias.shape[-1] // 2:] += shift
    return {"MLP_0": {**actor["MLP_0"], out: {**actor["MLP_0"][out], "bias": f32(bias)}}}


def with_history(opt, params, rng, count=3):
    """Adam moments as after `count` steps: mu ~ N(0, 0.01^2), nu = 0.01."""
    return opt._replace(count=jnp.asarray(count, jnp.int32), mu=spread(params, rng, 0.01),
                        nu=jax.tree.map(lambda x: f32(np.full(x.shape, 0.01)), params))


def make_batch(seed, spec=SPEC, b=B, done_frac=0.3):
    """A batch with s' independent of s and about done_frac terminal transitions."""
    rng = np.random.default_rng(seed)
    done = rng.uniform(size=b) < done_frac
    done[:2] = [True, False]
    return Transition(f32(rng.normal(size=(b, spec.obs_dim))), f32(np.tanh(rng.normal(size=(b, spec.action_dim)))),
                      f32(rng.normal(size=b)), f32(rng.normal(size=(b, spec.obs_dim))), jnp.asarray(done),
                      jnp.zeros(b, bool))


def np_adam(opt):
    return {"count": int(opt.count), "mu": npref.f64(opt.mu), "nu": npref.f64(opt.nu)}


def np_batch(batch):
    return {k: np.asarray(getattr(batch, k), np.float64) for k in ("obs", "action", "reward", "next_obs", "terminated")}


def normal(key, shape):
    return np.asarray(jax.random.normal(key, shape), np.float64)


def assert_step(got, want, before, name, rtol=2e-5):
    """got (float32, from jax) equals want (float64) to rtol of the step's size want - before,
    plus float32 storage rounding; and the step is not negligible."""
    leaves = zip(jax.tree.leaves(got), jax.tree.leaves(want), jax.tree.leaves(before), strict=True)
    for i, (g, w, b) in enumerate(leaves):
        g, w, b = (np.asarray(x, np.float64) for x in (g, w, b))
        step = np.abs(w - b).max()
        assert step > 1e-4, f"{name} leaf {i}: the reference barely moves ({step}); the check would be weak"
        tol = rtol * step + 2 * np.spacing(np.abs(w).astype(np.float32)).astype(np.float64)
        err = np.abs(g - w)
        assert np.all(err <= tol), f"{name} leaf {i}: max error {err.max():.3g} for a step of {step:.3g}"


def assert_metrics(got, want, rtol=1e-5, atol=1e-6):
    for k, v in want.items():
        np.testing.assert_allclose(float(got[k]), v, rtol=rtol, atol=atol, err_msg=k)


# ---------------------------------------------------------------------------------------- UPQ
def perturbed(st, seed):
    """A UPQ (or SAC) state with spread parameters, target critics apart and Adam history."""
    rng = np.random.default_rng(seed)
    actor = shift_log_std(spread(st.actor, rng, 0.6), -1.0)
    critic = spread(st.critic, rng, 0.5)
    target_critic = jax.tree.map(lambda c: f32(np.asarray(c) + rng.normal(0.0, 0.3, c.shape)), critic)
    return st.replace(actor=actor, critic=critic, target_critic=target_critic, log_alpha=f32(np.log(0.7)),
                      actor_opt=with_history(st.actor_opt, actor, rng),
                      critic_opt=with_history(st.critic_opt, critic, rng),
                      alpha_opt=with_history(st.alpha_opt, st.log_alpha, rng))


def np_upq(st):
    return {"actor": npref.f64(st.actor), "critic": npref.f64(st.critic),
            "target_critic": npref.f64(st.target_critic), "log_alpha": np.float64(st.log_alpha),
            "actor_opt": np_adam(st.actor_opt), "critic_opt": np_adam(st.critic_opt),
            "alpha_opt": np_adam(st.alpha_opt)}


UPQ_HP = {"beta": 0.3, "gamma": 0.9, "tau": 0.3, "actor_lr": 1.0, "critic_lr": 1.0, "alpha_lr": 1.0,
          "target_entropy": -1.5}


def check_upq_like(state, new, m, ref_new, ref_m):
    before = np_upq(state)
    assert_metrics(m, ref_m)
    for name in ("actor", "critic", "target_critic", "log_alpha"):
        assert_step(getattr(new, name), ref_new[name], before[name], name)
    for name in ("actor_opt", "critic_opt", "alpha_opt"):
        opt = getattr(new, name)
        assert int(opt.count) == ref_new[name]["count"] == before[name]["count"] + 1
        assert_step(opt.mu, ref_new[name]["mu"], before[name]["mu"], f"{name}.mu")
        assert_step(opt.nu, ref_new[name]["nu"], before[name]["nu"], f"{name}.nu", rtol=1e-4)
    assert int(new.step) == int(state.step) + 1


@pytest.mark.parametrize("target", ["member", "ensemble"])
def test_upq_update_matches_numpy(target):
    """Eq. 3-6 with beta > 0, alpha != 1, terminal transitions and s' != s: target (member's or
    the ensemble's target Q minus alpha log pi_E(a'|s') minus beta U(s', a'), a' ~ pi_E(s')),
    critic MSE, actor loss alpha log pi_E - Q_E, temperature loss, Adam, Polyak averaging."""
    state = perturbed(blank(upq.init, upq.UPQConfig(SPEC, 3, target)), 0)
    batch = make_batch(7)
    assert 0 < int(batch.terminated.sum()) < B
    key = jax.random.key(11)
    hp = upq.UPQHParams.create(SPEC.action_dim, **UPQ_HP)
    new, m = jax.jit(upq.update)(state, batch, key, hp)
    k_next, k_pi = jax.random.split(key)
    ref_new, ref_m = npref.upq_update(np_upq(state), np_batch(batch), normal(k_next, (B, SPEC.action_dim)),
                                      normal(k_pi, (B, SPEC.action_dim)), UPQ_HP, target)
    assert ref_m["u_mean"] > 0.05 and np.abs(npref.actor(npref.member(state.actor, 0), batch.obs)[0]).mean() > 0.3
    check_upq_like(state, new, m, ref_new, ref_m)


def test_single_member_update_is_plain_sac():
    """N = 1, beta = 0 (`sac.update`): rlkit's twin-Q SAC step, written without any ensemble."""
    st = perturbed(blank(sac.init, SPEC), 3)
    batch = make_batch(8)
    hp_np = {**UPQ_HP, "beta": 0.0}
    hp = sac.hparams(SPEC.action_dim, **{k: v for k, v in hp_np.items() if k != "beta"})
    key = jax.random.key(12)
    new, m = jax.jit(sac.update)(st, batch, key, hp)
    k_next, k_pi = jax.random.split(key)
    ref_new, ref_m = npref.sac_update(np_upq(st), np_batch(batch), normal(k_next, (B, SPEC.action_dim)),
                                      normal(k_pi, (B, SPEC.action_dim)), hp_np)
    check_upq_like(st, new, m, ref_new, ref_m)


# ---------------------------------------------------------------------------------------- CQL
CQL_VARIANTS = {
    "warm-start": dict(step=0, cfg={}),
    "q-phase": dict(step=7, cfg={}),
    "next-obs-stochastic": dict(step=7, cfg={"next_actions_at": "next_obs", "deterministic_backup": False}),
    "lagrange": dict(step=7, cfg={"with_lagrange": True}),
}
CQL_HP = {"gamma": 0.9, "tau": 0.3, "actor_lr": 1.0, "critic_lr": 1.0, "alpha_lr": 1.0, "alpha_prime_lr": 1.0,
          "target_entropy": -2.5, "min_q_weight": 2.0, "lagrange_threshold": 0.5, "temperature": 0.7}


def cql_state(cfg, step, seed=0):
    st = blank(cql.init, cfg)
    rng = np.random.default_rng(seed + 200)
    actor = shift_log_std(spread(st.actor, rng, 0.6), -1.0)
    critic = spread(st.critic, rng, 0.5)
    target_critic = jax.tree.map(lambda c: f32(np.asarray(c) + rng.normal(0.0, 0.3, c.shape)), critic)
    return st.replace(actor=actor, critic=critic, target_critic=target_critic,
                      log_alpha=f32(np.log(0.6)), log_alpha_prime=f32(np.log(1.5)),
                      actor_opt=with_history(st.actor_opt, actor, rng),
                      critic_opt=with_history(st.critic_opt, critic, rng),
                      alpha_opt=with_history(st.alpha_opt, st.log_alpha, rng),
                      alpha_prime_opt=with_history(st.alpha_prime_opt, st.log_alpha_prime, rng),
                      step=jnp.asarray(step, jnp.int32))


def np_cql(st):
    return {"actor": npref.f64(st.actor), "critic": npref.f64(st.critic),
            "target_critic": npref.f64(st.target_critic), "log_alpha": np.float64(st.log_alpha),
            "log_alpha_prime": np.float64(st.log_alpha_prime), "step": int(st.step),
            **{f: np_adam(getattr(st, f)) for f in ("actor_opt", "critic_opt", "alpha_opt", "alpha_prime_opt")}}


def cql_draws(key, a_dim=SPEC.action_dim):
    """The update's draws from its key, as `cql.update` splits it."""
    k_pi, k_next, k_rand, k_curr, k_nrep = jax.random.split(key, 5)
    return {"pi": normal(k_pi, (B, a_dim)), "next": normal(k_next, (B, a_dim)),
            "random": np.asarray(jax.random.uniform(k_rand, (K, B, a_dim), minval=-1.0, maxval=1.0), np.float64),
            "curr": normal(k_curr, (K, B, a_dim)), "nrep": normal(k_nrep, (K, B, a_dim))}


@pytest.mark.parametrize("variant", list(CQL_VARIANTS))
def test_cql_update_matches_numpy(variant):
    """The conservative term (uniform actions weighted by 0.5^A, pi(.|s) actions by log pi(a|s),
    pi(.|s') actions by log pi(a'|s') scored at s, or at s' with next_actions_at="next_obs"), the
    deterministic (or entropy) backup, the behaviour-cloning warm start for the first bc_steps,
    the Lagrange multiplier's step, Adam and the soft target update."""
    v = CQL_VARIANTS[variant]
    flags = {"with_lagrange": False, "deterministic_backup": True, "next_actions_at": "obs", "bc_steps": 5, **v["cfg"]}
    cfg = cql.CQLConfig(SPEC, num_random=K, **flags)
    state = cql_state(cfg, v["step"])
    batch = make_batch(9)
    key = jax.random.key(13)
    hp = cql.CQLHParams.create(SPEC.action_dim, **CQL_HP)
    new, m = jax.jit(cql.update)(state, batch, key, hp)
    ref_new, ref_m = npref.cql_update(np_cql(state), np_batch(batch), cql_draws(key), CQL_HP, flags)
    assert_metrics(m, ref_m)
    before = np_cql(state)
    names = ["actor", "critic", "target_critic", "log_alpha"] + (["log_alpha_prime"] if flags["with_lagrange"] else [])
    for name in names:
        assert_step(getattr(new, name), ref_new[name], before[name], name)
    if not flags["with_lagrange"]:
        assert float(new.log_alpha_prime) == float(state.log_alpha_prime)
    for name in ("actor_opt", "critic_opt", "alpha_opt"):
        assert int(getattr(new, name).count) == before[name]["count"] + 1
        assert_step(getattr(new, name).mu, ref_new[name]["mu"], before[name]["mu"], f"{name}.mu")
    assert int(new.step) == v["step"] + 1


def test_lagrange_multiplier_rises_above_the_threshold_and_falls_below():
    """alpha' grows while min_q_weight * gap exceeds the threshold (the Q gap is too wide) and
    shrinks otherwise (official CQL: alpha' maximises alpha' (min_q_weight gap - threshold))."""
    cfg = cql.CQLConfig(SPEC, num_random=K, with_lagrange=True, bc_steps=0)
    state = cql_state(cfg, 3, seed=1).replace(alpha_prime_opt=blank(cql.init, cfg).alpha_prime_opt)
    batch = make_batch(10)
    update = jax.jit(cql.update)
    hp = cql.CQLHParams.create(SPEC.action_dim, alpha_prime_lr=0.1)
    _, m = update(state, batch, jax.random.key(14), hp)
    gap = float(hp.min_q_weight * m["cql_gap"])
    for threshold, direction in ((gap - 1.0, 1.0), (gap + 1.0, -1.0)):
        new, _ = update(state, batch, jax.random.key(14), hp.replace(lagrange_threshold=jnp.float32(threshold)))
        moved = float(new.log_alpha_prime) - float(state.log_alpha_prime)
        assert np.sign(moved) == direction and abs(moved) > 1e-3, (threshold, gap, moved)

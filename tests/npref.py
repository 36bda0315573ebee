"""Independent numpy references (float64) for the networks, the paper's equations and whole updates.

The update references (`upq_update`, `sac_update`, `cql_update`) are written from the papers'
and the official code's formulas with hand-derived backpropagation through the MLPs, the
tanh-Gaussian and the mixture moments; they share nothing with the package but the layout of
its parameter trees (flax's ``{"Dense_k": {"kernel", "bias"}}``) and, given to them as arrays,
the random draws of the update under test.
"""

from __future__ import annotations

import jax
import numpy as np

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
ADAM_B1, ADAM_B2, ADAM_EPS = 0.9, 0.999, 1e-8  # PyTorch's Adam defaults (Off2OnRL, CQL)


def f64(tree):
    """A pytree's leaves as float64 numpy arrays."""
    return jax.tree.map(lambda x: np.asarray(x, np.float64), tree)


def _layer_names(tree):
    return sorted(tree, key=lambda n: int(n.split("_")[-1]))


def _dense_layers(tree):
    return [(np.asarray(tree[n]["kernel"], np.float64), np.asarray(tree[n]["bias"], np.float64))
            for n in _layer_names(tree)]


def mlp(layers, x):
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        if i < len(layers) - 1:
            x = np.maximum(x, 0.0)
    return x


def mlp_grad(layers, x, dout):
    """relu MLP at x [R, D] with the gradient dout [R, out] of some loss w.r.t. its output ->
    (output [R, out], [(dW, db)] per layer, d loss / d x [R, D])."""
    inputs, pre = [], []
    h = x
    for i, (w, b) in enumerate(layers):
        inputs.append(h)
        z = h @ w + b
        pre.append(z)
        h = np.maximum(z, 0.0) if i < len(layers) - 1 else z
    grads, g = [], dout
    for i in reversed(range(len(layers))):
        if i < len(layers) - 1:
            g = g * (pre[i] > 0)
        grads.append((inputs[i].T @ g, g.sum(0)))
        g = g @ layers[i][0].T
    return h, grads[::-1], g


def _tree_of(names, grads):
    return {n: {"kernel": dw, "bias": db} for n, (dw, db) in zip(names, grads, strict=True)}


def actor(params, obs, mlp_fn=mlp):
    """flax Actor params -> (mu, log_std) in numpy (`mlp_fn(layers, x)`: the torso, `mlp` by default)."""
    out = mlp_fn(_dense_layers(params["MLP_0"]), np.asarray(obs, np.float64))
    a = out.shape[-1] // 2
    return out[..., :a], np.clip(out[..., a:], LOG_STD_MIN, LOG_STD_MAX)


def actor_grad(params, obs, d_mu_fn):
    """Actor at obs [R, O]; `d_mu_fn(mu, log_std) -> (dL/dmu, dL/dlog_std)` (both [R, A]) gives
    the loss's gradient w.r.t. the heads (log_std after its clip): returns (mu, log_std, grad tree)."""
    layers = _dense_layers(params["MLP_0"])
    out = mlp(layers, np.asarray(obs, np.float64))
    a = out.shape[-1] // 2
    mu, raw = out[:, :a], out[:, a:]
    log_std = np.clip(raw, LOG_STD_MIN, LOG_STD_MAX)
    d_mu, d_ls = d_mu_fn(mu, log_std)
    d_raw = d_ls * ((raw > LOG_STD_MIN) & (raw < LOG_STD_MAX))
    _, grads, _ = mlp_grad(layers, np.asarray(obs, np.float64), np.concatenate([d_mu, d_raw], -1))
    return mu, log_std, {"MLP_0": _tree_of(_layer_names(params["MLP_0"]), grads)}


def twin_q(params, obs, act, mlp_fn=mlp):
    """flax TwinCritic params -> q [2, B] in numpy (`mlp_fn(layers, x)`: each head, `mlp` by default)."""
    layers = _dense_layers(params["VmapMLP_0"])
    x = np.concatenate([np.asarray(obs, np.float64), np.asarray(act, np.float64)], -1)
    return np.stack([mlp_fn([(w[h], b[h]) for w, b in layers], x)[..., 0] for h in range(2)])


def twin_q_grad(params, obs, act, dq):
    """q [2, R] at (obs [R, O], act [R, A]) and, for dL/dq = dq [2, R]: (grad tree, dL/dact [R, A])."""
    tree = params["VmapMLP_0"]
    names, layers = _layer_names(tree), _dense_layers(tree)
    obs = np.asarray(obs, np.float64)
    x = np.concatenate([obs, np.asarray(act, np.float64)], -1)
    qs, per_head, d_act = [], [], 0.0
    for h in range(2):
        q, grads, dx = mlp_grad([(w[h], b[h]) for w, b in layers], x, dq[h][:, None])
        qs.append(q[:, 0])
        per_head.append(grads)
        d_act = d_act + dx[:, obs.shape[1]:]
    stacked = [(np.stack([g[i][0] for g in per_head]), np.stack([g[i][1] for g in per_head]))
               for i in range(len(layers))]
    return np.stack(qs), {"VmapMLP_0": _tree_of(names, stacked)}, d_act


def density_w(params, obs, action):
    """Off2OnRL's density-ratio net w(s, a) >= 0 (relu MLP, relu on the output): [B]."""
    x = np.concatenate([np.asarray(obs, np.float64), np.asarray(action, np.float64)], -1)
    return np.maximum(mlp(_dense_layers(params), x), 0.0)[..., 0]


def member(tree, i):
    return jax.tree.map(lambda x: np.asarray(x)[i], tree)


def stack_members(trees):
    return jax.tree.map(lambda *xs: np.stack(xs), *trees)


def mixture_moments(mu, std):
    """Eq. 2 from the paper's formula literally: mu [N,B,A], std [N,B,A]."""
    mu_e = mu.mean(0)
    var_e = (std**2 + mu**2).mean(0) - mu_e**2
    return mu_e, np.sqrt(var_e)


def tanh_gaussian_logp(u, mu, std):
    """log density of a = tanh(u), u ~ N(mu, std^2): change of variables, summed over dims, with
    log(1 - tanh(u)^2) = log(sech(u)^2) = -2 log cosh(u) (finite where tanh(u) rounds to 1)."""
    logn = -0.5 * ((u - mu) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    log_cosh = np.abs(u) + np.log1p(np.exp(-2.0 * np.abs(u))) - np.log(2.0)
    return (logn + 2.0 * log_cosh).sum(-1)


def arrays(tree):
    """A pytree's leaves as numpy arrays (typed PRNG keys as their raw data)."""
    import jax.numpy as jnp

    def conv(x):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    return [conv(x) for x in jax.tree.leaves(tree)]


# ------------------------------------------------------------------------------ optimisation
def adam(params, grads, opt, lr):
    """One PyTorch-style Adam step from opt = {"count", "mu", "nu"}: (params, opt)."""
    t = opt["count"] + 1
    mu = jax.tree.map(lambda m, g: ADAM_B1 * m + (1 - ADAM_B1) * g, opt["mu"], grads)
    nu = jax.tree.map(lambda v, g: ADAM_B2 * v + (1 - ADAM_B2) * g * g, opt["nu"], grads)
    new = jax.tree.map(lambda p, m, v: p - lr * (m / (1 - ADAM_B1**t)) / (np.sqrt(v / (1 - ADAM_B2**t)) + ADAM_EPS),
                       params, mu, nu)
    return new, {"count": t, "mu": mu, "nu": nu}


def polyak(target, online, tau):
    return jax.tree.map(lambda t, o: (1 - tau) * t + tau * o, target, online)


def temperature_grad(log_prob, target_entropy):
    """d/d log_alpha of SAC's temperature loss -mean(log_alpha (log pi + target entropy))."""
    return -np.mean(log_prob + target_entropy)


def _sampled_logp_grads(u, eps, std, scale):
    """d(scale * log pi(a|s)) / d(mu, std) for a = tanh(u), u = mu + std * eps reparameterised."""
    t = np.tanh(u)
    return scale * 2.0 * t, scale * (2.0 * t * eps - 1.0 / std)


def _min_head_dq(q, coef):
    """dL/dq [2, R] of L = sum_r coef_r min(q_0r, q_1r) (the gradient goes to the smaller head)."""
    lower = (q[1] < q[0]).astype(np.float64)
    return np.stack([coef * (1 - lower), coef * lower])


# ------------------------------------------------------------------------------ UPQ / SAC
def _ensemble_sample(actors, obs, eps):
    """Eq. 2 and a' = tanh(mu_E + std_E eps): (a, log pi_E(a), mu_E, std_E, clipped?)."""
    heads = [actor(p, obs) for p in actors]
    mu_e, std_e = mixture_moments(np.stack([m for m, _ in heads]), np.exp(np.stack([s for _, s in heads])))
    inside = (std_e > np.exp(LOG_STD_MIN)) & (std_e < np.exp(LOG_STD_MAX))
    std_e = np.clip(std_e, np.exp(LOG_STD_MIN), np.exp(LOG_STD_MAX))
    u = mu_e + std_e * eps
    return np.tanh(u), tanh_gaussian_logp(u, mu_e, std_e), u, mu_e, std_e, inside


def upq_update(state, batch, eps_next, eps_pi, hp, target="member"):
    """One UPQ step (paper Eq. 3-6) over N twin-Q members, all losses at the old parameters.

    state: {"actor", "critic", "target_critic"} stacked [N, ...], "log_alpha", and "actor_opt",
    "critic_opt", "alpha_opt" as {"count", "mu", "nu"}; batch: numpy fields of a Transition;
    eps_next / eps_pi [B, A]: the standard normal draws of a' ~ pi_E(s') and a ~ pi_E(s);
    hp: dict of the hyperparameters. Returns (new state, metrics).
    """
    n = jax.tree.leaves(state["actor"])[0].shape[0]
    actors = [member(state["actor"], i) for i in range(n)]
    critics = [member(state["critic"], i) for i in range(n)]
    targets = [member(state["target_critic"], i) for i in range(n)]
    obs, act, nobs = batch["obs"], batch["action"], batch["next_obs"]
    b = obs.shape[0]
    alpha = float(np.exp(state["log_alpha"]))

    # Eq. 3-4: a' ~ pi_E(.|s'), U = population std of the members' target Q, the penalised target
    a_next, logp_next, *_ = _ensemble_sample(actors, nobs, eps_next)
    q_next = np.stack([twin_q(t, nobs, a_next).min(0) for t in targets])  # [N, B]
    u_next = np.sqrt(((q_next - q_next.mean(0)) ** 2).mean(0))
    v = q_next if target == "member" else np.repeat(q_next.mean(0, keepdims=True), n, 0)
    y = batch["reward"] + hp["gamma"] * (1.0 - batch["terminated"]) * (v - alpha * logp_next - hp["beta"] * u_next)

    # Eq. 5: sum over members and heads of the mean squared error to the target
    critic_grads, per_head, q_data = [], [], []
    for i in range(n):
        q = twin_q(critics[i], obs, act)
        _, g, _ = twin_q_grad(critics[i], obs, act, 2.0 * (q - y[i]) / b)
        critic_grads.append(g)
        per_head.append(((q - y[i]) ** 2).mean(1))
        q_data.append(q.min(0))

    # Eq. 6: mean(alpha log pi_E(a|s) - Q_E(s, a)), a = tanh(mu_E + std_E eps) reparameterised
    a, logp, u, mu_e, std_e, inside = _ensemble_sample(actors, obs, eps_pi)
    d_a, q_pi = 0.0, []
    for i in range(n):
        q = twin_q(critics[i], obs, a)
        q_pi.append(q.min(0))
        d_a = d_a + twin_q_grad(critics[i], obs, a, _min_head_dq(q, np.full(b, -1.0 / (n * b))))[2]
    actor_loss = np.mean(alpha * logp - np.mean(q_pi, 0))
    d_u = d_a * (1.0 - a**2)
    lp_mu, lp_std = _sampled_logp_grads(u, eps_pi, std_e, alpha / b)
    d_mu_e, d_std_e = d_u + lp_mu, (d_u * eps_pi + lp_std) * inside
    d_var = d_std_e / (2.0 * std_e)  # std_E = sqrt(var_E), var_E = mean_i(sigma_i^2 + mu_i^2) - mu_E^2
    actor_grads = []
    for i in range(n):
        def heads(mu_i, ls_i):
            return d_mu_e / n + d_var * 2.0 * (mu_i - mu_e) / n, d_var * 2.0 * np.exp(2.0 * ls_i) / n

        actor_grads.append(actor_grad(actors[i], obs, heads)[2])

    critic, critic_opt = adam(state["critic"], stack_members(critic_grads), state["critic_opt"], hp["critic_lr"])
    actor_new, actor_opt = adam(state["actor"], stack_members(actor_grads), state["actor_opt"], hp["actor_lr"])
    log_alpha, alpha_opt = adam(state["log_alpha"], temperature_grad(logp, hp["target_entropy"]),
                                state["alpha_opt"], hp["alpha_lr"])
    new = {"actor": actor_new, "critic": critic, "target_critic": polyak(state["target_critic"], critic, hp["tau"]),
           "log_alpha": log_alpha, "actor_opt": actor_opt, "critic_opt": critic_opt, "alpha_opt": alpha_opt}
    metrics = {"critic_loss": np.mean(per_head), "actor_loss": actor_loss, "alpha": alpha,
               "q_mean": np.mean(q_data), "u_mean": np.mean(u_next), "entropy": -np.mean(logp),
               "target_mean": np.mean(y if target == "member" else y[0])}
    return new, metrics


def sac_update(state, batch, eps_next, eps_pi, hp):
    """Plain twin-Q SAC with automatic temperature (rlkit's SACTrainer), one agent, no ensemble:
    the reference the N = 1, beta = 0 UPQ update must equal. Same layout as `upq_update`, with
    the member axis of size 1."""
    pol, crit, targ = (member(state[k], 0) for k in ("actor", "critic", "target_critic"))
    obs, act, nobs = batch["obs"], batch["action"], batch["next_obs"]
    b = obs.shape[0]
    alpha = float(np.exp(state["log_alpha"]))

    mu_n, ls_n = actor(pol, nobs)
    u_n = mu_n + np.exp(ls_n) * eps_next
    q_targ = twin_q(targ, nobs, np.tanh(u_n)).min(0) - alpha * tanh_gaussian_logp(u_n, mu_n, np.exp(ls_n))
    y = batch["reward"] + hp["gamma"] * (1.0 - batch["terminated"]) * q_targ
    q = twin_q(crit, obs, act)
    _, critic_grad, _ = twin_q_grad(crit, obs, act, 2.0 * (q - y) / b)

    cache = {}

    def heads(mu, log_std):
        std = np.exp(log_std)
        u = mu + std * eps_pi
        a = np.tanh(u)
        q_pi = twin_q(crit, obs, a)
        d_a = twin_q_grad(crit, obs, a, _min_head_dq(q_pi, np.full(b, -1.0 / b)))[2]
        lp_mu, lp_std = _sampled_logp_grads(u, eps_pi, std, alpha / b)
        d_u = d_a * (1.0 - a**2)
        cache["logp"] = tanh_gaussian_logp(u, mu, std)
        cache["loss"] = np.mean(alpha * cache["logp"] - q_pi.min(0))
        return d_u + lp_mu, (d_u * eps_pi + lp_std) * std  # d std / d log_std = std

    _, _, actor_grad_tree = actor_grad(pol, obs, heads)
    critic, critic_opt = adam(state["critic"], stack_members([critic_grad]), state["critic_opt"], hp["critic_lr"])
    actor_new, actor_opt = adam(state["actor"], stack_members([actor_grad_tree]), state["actor_opt"], hp["actor_lr"])
    log_alpha, alpha_opt = adam(state["log_alpha"], temperature_grad(cache["logp"], hp["target_entropy"]),
                                state["alpha_opt"], hp["alpha_lr"])
    new = {"actor": actor_new, "critic": critic, "target_critic": polyak(state["target_critic"], critic, hp["tau"]),
           "log_alpha": log_alpha, "actor_opt": actor_opt, "critic_opt": critic_opt, "alpha_opt": alpha_opt}
    metrics = {"critic_loss": np.mean((q - y) ** 2), "actor_loss": cache["loss"], "alpha": alpha,
               "q_mean": np.mean(q.min(0)), "entropy": -np.mean(cache["logp"]), "target_mean": np.mean(y)}
    return new, metrics


# ------------------------------------------------------------------------------ CQL
def _logsumexp(x, axis):
    m = x.max(axis, keepdims=True)
    return (m + np.log(np.exp(x - m).sum(axis, keepdims=True))).squeeze(axis)


def _softmax(x, axis):
    e = np.exp(x - x.max(axis, keepdims=True))
    return e / e.sum(axis, keepdims=True)


def cql_update(state, batch, draws, hp, cfg):
    """One CQL(H) step of the official code (rlkit `cql.py`) for one agent.

    draws: the update's random draws {"pi", "next": [B, A] standard normals; "random": [K, B, A]
    uniform actions; "curr", "nrep": [K, B, A] standard normals of the K actions ~ pi(.|s) and
    ~ pi(.|s')}. cfg: {"with_lagrange", "deterministic_backup", "next_actions_at", "bc_steps"}.
    state: actor, critic, target_critic, log_alpha, log_alpha_prime, step and the four Adam
    states (actor_opt, critic_opt, alpha_opt, alpha_prime_opt). Returns (new state, metrics).
    """
    pol, crit, targ = state["actor"], state["critic"], state["target_critic"]
    obs, act, nobs = batch["obs"], batch["action"], batch["next_obs"]
    b, a_dim = act.shape
    k = draws["random"].shape[0]
    alpha = float(np.exp(state["log_alpha"]))
    alpha_prime = float(np.clip(np.exp(state["log_alpha_prime"]), 0.0, 1e6))
    in_bc = int(state["step"]) < cfg["bc_steps"]

    # policy loss: alpha log pi(a|s) - min Q(s, a) (or, during the warm start, - log pi(a_data|s))
    cache = {}

    def heads(mu, log_std):
        std = np.exp(log_std)
        u = mu + std * draws["pi"]
        a = np.tanh(u)
        cache["logp"] = tanh_gaussian_logp(u, mu, std)
        lp_mu, lp_std = _sampled_logp_grads(u, draws["pi"], std, alpha / b)
        d_mu, d_std = lp_mu, lp_std
        if in_bc:
            x = np.arctanh(np.clip(act, -1 + 1e-6, 1 - 1e-6))
            z = (x - mu) / std
            bc_logp = tanh_gaussian_logp(x, mu, std)
            cache["loss"] = np.mean(alpha * cache["logp"] - bc_logp)
            d_mu = d_mu - z / std / b
            d_std = d_std - (z**2 - 1.0) / std / b
        else:
            q_pi = twin_q(crit, obs, a)
            cache["loss"] = np.mean(alpha * cache["logp"] - q_pi.min(0))
            d_u = twin_q_grad(crit, obs, a, _min_head_dq(q_pi, np.full(b, -1.0 / b)))[2] * (1.0 - a**2)
            d_mu, d_std = d_mu + d_u, d_std + d_u * draws["pi"]
        return d_mu, d_std * std

    mu, log_std, actor_grads = actor_grad(pol, obs, heads)
    std = np.exp(log_std)
    mu_n, ls_n = actor(pol, nobs)
    std_n = np.exp(ls_n)

    # the backup (deterministic: no entropy term) at a' ~ pi(.|s')
    u_next = mu_n + std_n * draws["next"]
    q_targ = twin_q(targ, nobs, np.tanh(u_next)).min(0)
    if not cfg["deterministic_backup"]:
        q_targ = q_targ - alpha * tanh_gaussian_logp(u_next, mu_n, std_n)
    y = batch["reward"] + hp["gamma"] * (1.0 - batch["terminated"]) * q_targ

    # the conservative term: importance-sampled logsumexp over K uniform, K pi(.|s) and K pi(.|s')
    # actions, each minus its log-density (uniform: log 0.5^A), minus Q at the dataset actions
    u_curr = mu + std * draws["curr"]
    u_nrep = mu_n + std_n * draws["nrep"]
    next_at = obs if cfg["next_actions_at"] == "obs" else nobs
    groups = [(obs, draws["random"], np.full((k, b), np.log(0.5**a_dim))),
              (next_at, np.tanh(u_nrep), tanh_gaussian_logp(u_nrep, mu_n, std_n)),
              (obs, np.tanh(u_curr), tanh_gaussian_logp(u_curr, mu, std))]
    q_data = twin_q(crit, obs, act)  # [2, B]
    q_groups = [np.stack([twin_q(crit, o, acts[j]) for j in range(k)], 1) for o, acts, _ in groups]  # [2, K, B]
    cat = np.concatenate([q - logd[None] for q, (_, _, logd) in zip(q_groups, groups, strict=True)], 1)
    temp = hp["temperature"]
    gap = (temp * _logsumexp(cat / temp, 1)).mean(1) - q_data.mean(1)  # [2]
    td = ((q_data - y) ** 2).mean(1).sum()
    weight = hp["min_q_weight"] * (alpha_prime if cfg["with_lagrange"] else 1.0)
    penalty = hp["min_q_weight"] * gap
    if cfg["with_lagrange"]:
        penalty = alpha_prime * (penalty - hp["lagrange_threshold"])

    _, grads, _ = twin_q_grad(crit, obs, act, 2.0 * (q_data - y) / b - weight / b)
    soft = weight / b * _softmax(cat / temp, 1)  # [2, 3K, B]
    for gi, (o, acts, _) in enumerate(groups):
        for j in range(k):
            _, g, _ = twin_q_grad(crit, o, acts[j], soft[:, gi * k + j])
            grads = jax.tree.map(np.add, grads, g)

    critic, critic_opt = adam(crit, grads, state["critic_opt"], hp["critic_lr"])
    actor_new, actor_opt = adam(pol, actor_grads, state["actor_opt"], hp["actor_lr"])
    log_alpha, alpha_opt = adam(state["log_alpha"], temperature_grad(cache["logp"], hp["target_entropy"]),
                                state["alpha_opt"], hp["alpha_lr"])
    new = {"actor": actor_new, "critic": critic, "target_critic": polyak(targ, critic, hp["tau"]),
           "log_alpha": log_alpha, "actor_opt": actor_opt, "critic_opt": critic_opt, "alpha_opt": alpha_opt,
           "log_alpha_prime": state["log_alpha_prime"], "alpha_prime_opt": state["alpha_prime_opt"],
           "step": int(state["step"]) + 1}
    if cfg["with_lagrange"]:
        # alpha' maximises alpha' (min_q_weight gap - threshold), averaged over the twin heads
        gap_c = hp["min_q_weight"] * gap - hp["lagrange_threshold"]
        ap_grad = -0.5 * np.exp(state["log_alpha_prime"]) * gap_c.sum()
        new["log_alpha_prime"], new["alpha_prime_opt"] = adam(state["log_alpha_prime"], ap_grad,
                                                              state["alpha_prime_opt"], hp["alpha_prime_lr"])
    metrics = {"critic_loss": td / 2.0, "cql_penalty": penalty.sum(), "cql_gap": gap.mean(),
               "actor_loss": cache["loss"], "alpha": alpha, "alpha_prime": alpha_prime,
               "q_data": q_data.mean(), "q_random": q_groups[0].mean(), "entropy": -np.mean(cache["logp"])}
    return new, metrics

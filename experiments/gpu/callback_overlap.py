"""Does host work started by one `jax.pure_callback` and awaited by a later one overlap the
device work placed between them (ordered by `lax.optimization_barrier`)? The mechanism behind
`Env.step_begin` / `Env.step_end`. Times a scan of `--steps` steps of a device computation of
about `--compute-ms` alone, with a synchronous callback of `--host-ms` host work beside it
(`seq`), and with that host work started before and awaited after it (`split`); the host work
busy-waits (holding the GIL, as numpy does) or sleeps. One JSON line per variant.
    python3 experiments/gpu/callback_overlap.py [--host-ms 2] [--size 4096] [--matmuls 8]
"""

import argparse
import concurrent.futures as cf
import itertools
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

p = argparse.ArgumentParser()
p.add_argument("--host-ms", type=float, default=2.0)
p.add_argument("--size", type=int, default=4096)
p.add_argument("--matmuls", type=int, default=8)
p.add_argument("--steps", type=int, default=100)
a = p.parse_args()
pool, pending, tickets = cf.ThreadPoolExecutor(1), {}, itertools.count()
mode = ["busy"]


def host_work(x):
    t = time.perf_counter()
    if mode[0] == "sleep":
        time.sleep(a.host_ms / 1e3)
    else:
        while time.perf_counter() - t < a.host_ms / 1e3:
            pass
    return np.asarray(x) + 1


def begin(x):
    i = next(tickets)
    pending[i] = pool.submit(host_work, np.array(x))
    return np.full((), i, np.int32)


def end(t):
    return pending.pop(int(np.asarray(t))).result()


sd = jax.ShapeDtypeStruct((8,), jnp.float32)


def compute(m):
    for _ in range(a.matmuls):
        m = jnp.tanh(m @ m)
    return m


def body(variant):
    def f(c, _):
        x, m = c
        if variant == "seq":
            x = jax.pure_callback(host_work, sd, x)
            m = compute(m)
        elif variant == "split":
            t = jax.pure_callback(begin, jax.ShapeDtypeStruct((), jnp.int32), x)
            t, m = jax.lax.optimization_barrier((t, m))
            m = compute(m)
            t, m = jax.lax.optimization_barrier((t, m))
            x = jax.pure_callback(end, sd, t)
        else:
            m = compute(m)
        return (x, m), None
    return f


m0 = jnp.full((a.size, a.size), 1e-3, jnp.float32)
for w in ("busy", "sleep"):
    mode[0] = w
    for variant in ("compute", "seq", "split", "compute"):
        fn = jax.jit(lambda c, v=variant: jax.lax.scan(body(v), c, None, length=a.steps)[0])
        c = (jnp.zeros(8), m0)
        jax.block_until_ready(fn(c))
        best = []
        for _ in range(3):
            t0 = time.perf_counter()
            out = jax.block_until_ready(fn(c))
            best.append((time.perf_counter() - t0) / a.steps * 1e3)
        print(json.dumps({"variant": variant, "host_work": w, "host_ms": a.host_ms, "ms_per_step": min(best),
                          "host_calls_ok": float(out[0][0]) == (a.steps if variant != "compute" else 0),
                          "device": str(jax.devices()[0])}), flush=True)

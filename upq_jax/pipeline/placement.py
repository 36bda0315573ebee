"""Where a stage evaluates its policies: on the training device (in the collection's or the
training's scan) or on the host CPU beside it. The measurements behind `auto` are in
docs/performance.md."""

from __future__ import annotations

import contextlib
from concurrent.futures import ThreadPoolExecutor

import jax

from upq_jax import config as C

# Fine-tuning's auto evaluates in the training scan from this many runs (C MuJoCo, beside an
# accelerator): there the evaluation's host physics overlaps the updates (docs/performance.md).
TRAIN_EVAL_MIN_RUNS = 16


def finetune_auto_site(runs: int, beside_accelerator: bool) -> str:
    """Fine-tuning's "auto" evaluation site for `runs` vmapped runs: the training scan from
    `TRAIN_EVAL_MIN_RUNS` runs beside an accelerator (C MuJoCo backend), else the collection scan."""
    return "train" if beside_accelerator and runs >= TRAIN_EVAL_MIN_RUNS else "collect"


def eval_site(cfg: C.PretrainConfig | C.FinetuneConfig) -> str:
    """Where a stage evaluates: "host" (a CPU worker thread beside the accelerator) or on the
    training device ("device" when pretraining; "collect" or "train" when fine-tuning: in the
    collection's or the training's scan).

    "auto" is the host for pretraining beside an accelerator (C MuJoCo backend). For
    fine-tuning it is the training scan for sweeps of `TRAIN_EVAL_MIN_RUNS` runs or more beside
    an accelerator with the C MuJoCo backend (the evaluation's physics then overlaps the
    updates), else the collection scan (also on a CPU-only machine, whose cores the physics and
    the update share); the staggered schedule's is the training scan. The host site is available
    on request."""
    finetune = isinstance(cfg, C.FinetuneConfig)
    stage, inline = ("finetune", "collect") if finetune else ("pretrain", "device")
    try:
        jax.devices("cpu")
        host_ok = True
    except RuntimeError:  # JAX_PLATFORMS names no cpu platform
        host_ok = False
    if cfg.eval_on == "host" and cfg.backend != "mujoco":
        raise ValueError(f"--{stage}.eval-on host needs --{stage}.backend mujoco (the host steps C MuJoCo), "
                         f"got {cfg.backend}; use --{stage}.eval-on {inline}")
    if cfg.eval_on == "host" and not host_ok:
        raise ValueError(f"--{stage}.eval-on host needs JAX's cpu platform, which JAX_PLATFORMS leaves out; "
                         f"add cpu to it or use --{stage}.eval-on {inline}")
    if cfg.eval_on != "auto":
        return cfg.eval_on
    if finetune and cfg.schedule == "staggered":  # it evaluates in the training scan (config.check_schedule)
        return "train"
    beside_accelerator = cfg.backend == "mujoco" and jax.default_backend() != "cpu"
    if finetune:
        return finetune_auto_site(len(cfg.betas) * cfg.seeds, beside_accelerator)
    return "host" if host_ok and beside_accelerator else inline


@contextlib.contextmanager
def host_worker(site: str):
    """A one-thread pool for host evaluations when `site` is "host" (else None), shut down on exit."""
    worker = ThreadPoolExecutor(1, thread_name_prefix="host-eval") if site == "host" else None
    try:
        yield worker
    finally:
        if worker is not None:
            worker.shutdown(cancel_futures=True)


"""User-facing configuration of every stage, and the presets (`paper`, `quick`, `test`).

`paper` is the paper's setting (Off2OnRL / CQL defaults where the paper is silent); `quick`
finishes in minutes on a laptop CPU and is NOT comparable to the paper; `test` is the tiny
end-to-end configuration CI runs. `TASK_SETTINGS` holds a preset's departures for one task
(each with its reason).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Literal

from upq_jax.envs.core import DEFAULT_BACKEND
from upq_jax.networks import InitScheme, Precision

Backend = Literal["mjx", "mujoco"]
Sampling = Literal["balanced", "uniform", "symmetric"]
DataSource = Literal["auto", "d4rl", "minari", "generated"]
LogKind = Literal["none", "csv", "tensorboard", "wandb"]
PRESETS = ("paper", "quick", "test")


@dataclasses.dataclass
class DataConfig:
    """Where the offline dataset comes from (see `upq_jax.data.resolve_dataset`)."""

    dataset: Path | None = None
    """a D4RL-layout HDF5 file or a Minari dataset (its folder, main_data.hdf5 or id); default: --data.source"""
    source: DataSource = "auto"
    """auto: D4RL folder, then Minari, then generated; d4rl / minari: that one or fail; generated: generated only"""
    size: int | None = None
    """transitions to generate when no dataset exists (default: D4RL's size for the task)"""
    backend: Backend = DEFAULT_BACKEND
    """environment backend for generation (C MuJoCo: exact, and fastest on the CPU cores it threads over)"""
    seed: int = 0
    """seed of a generated dataset's rollouts"""


@dataclasses.dataclass
class WandbConfig:
    """Weights & Biases (with --log wandb): one W&B run per stage and run; WANDB_MODE=offline works."""

    project: str = "upq_jax"
    """the W&B project"""
    entity: str | None = None
    """the W&B team or user (default: your default entity)"""
    group: str | None = None
    """the W&B group of the runs (default: <task>/<preset>)"""


def log_kinds(kinds: tuple[str, ...]) -> tuple[str, ...]:
    """The loggers that --log values ask for (csv is on unless "none" is given); one-line
    ValueError for an unknown name or "none" beside tensorboard or wandb."""
    valid = LogKind.__args__
    bad = [k for k in kinds if k not in valid]
    if bad:
        raise ValueError(f"--log {bad[0]!r} is not a logger; valid: {', '.join(valid)}")
    if "none" in kinds:
        if set(kinds) - {"none", "csv"}:
            raise ValueError(f"--log none cannot be combined with {', '.join(sorted(set(kinds) - {'none', 'csv'}))}")
        return ()
    return tuple(dict.fromkeys(kinds or ("csv",)))


@dataclasses.dataclass
class PretrainConfig:
    """N CQL agents trained offline with different seeds (CQL official defaults)."""

    n_agents: int = 4
    """CQL agents, pretrained together (the ensemble's N)"""
    epochs: int = 1000
    """pretraining epochs"""
    steps_per_epoch: int = 1000
    """gradient updates per epoch and agent"""
    batch_size: int = 256
    """transitions per update"""
    hidden: tuple[int, ...] = (256, 256)
    """hidden layer widths of the actor and critics"""
    min_q_weight: float = 5.0
    """CQL's conservative penalty weight (alpha' without the Lagrange version)"""
    with_lagrange: bool = False
    """tune the penalty weight by dual gradient descent (CQL-Lagrange)"""
    lagrange_threshold: float = 10.0
    """CQL-Lagrange's target Q gap"""
    num_random: int = 10
    """sampled actions per state in CQL's log-sum-exp"""
    bc_steps: int = 40_000
    """updates whose actor loss is behaviour cloning before the CQL actor loss"""
    deterministic_backup: bool = True
    """leave the entropy term out of the critic target (CQL's default)"""
    next_actions_at: Literal["obs", "next_obs"] = "obs"
    """where CQL scores the actions a' ~ pi(.|s'): at s (the references' estimator) or at s'"""
    actor_lr: float = 1e-4
    """actor (and temperature) learning rate"""
    critic_lr: float = 3e-4
    """critic learning rate"""
    log_std_min: float = -20.0
    """floor of the actor's log std: -20 as rlkit's SAC, CORL and young-geng's JAX CQL (and
    Off2OnRL's fine-tuning); the official CQL code's actor floors it at -5"""
    normalize_obs: bool = False
    """the networks see the observations less the dataset's mean, over its std + 1e-3 (CORL's
    state normalisation; the official CQL code and Off2OnRL have none); the ensemble keeps the
    two, so fine-tuning normalises alike (`upq_jax.networks.AgentSpec`)"""
    net_init: InitScheme = "torch"
    """how the actor and critics start: torch U(+-1/sqrt(fan_in)) (PyTorch's nn.Linear), or
    rlkit as the official CQL code's (first layers U(+-1/16), hidden biases 0.1, output layers
    U(+-1e-3) for the policy and U(+-3e-3) for the critics; docs/implementation.md)"""
    precision: Precision = "float16-activations"
    """matmul precision of the networks: float16-activations (float16 products and hidden
    layers, float32 accumulation, output layer, parameters and optimiser states: TF32's rounding
    at half its bytes, 1.47x faster on a GPU and learning the same; docs/performance.md),
    default (JAX's: TF32 on GPUs, float32 on CPUs), float32, bfloat16 (bfloat16 products only)
    or bfloat16-activations (bfloat16 hidden layers too; upq_jax.networks)"""
    eval_every: int = 50
    """evaluate the agents after every k epochs and the last"""
    eval_episodes: int = 10
    """episodes per evaluation (each agent's deterministic policy and the ensemble's)"""
    eval_on: Literal["auto", "device", "host"] = "auto"
    """where evaluations run: "device" on the training device between epochs; "host" on the
    host CPU in a worker thread during the next epoch (mujoco backend only); "auto" picks host
    beside an accelerator and device otherwise. Either way an evaluation's returns are written
    into its epoch's row when the next epoch ends"""
    ckpt_every: int = 50
    """checkpoint after every k epochs and the last"""
    q_limit: float = 2.0
    """stop the run when an agent's mean Q on the data's actions leaves +- q_limit x max(1, max|r|)
    / (1 - gamma), past the bound of any policy's return (its critic diverges); 0: never"""
    backend: Backend = DEFAULT_BACKEND
    """environment backend for evaluation"""
    seed: int = 0
    """seed of the agents' initialisation, batches and evaluations"""


@dataclasses.dataclass
class FinetuneConfig:
    """Online fine-tuning of the pretrained ensemble (Off2OnRL official defaults)."""

    betas: tuple[float, ...] = (0.1, 0.01, 0.001, 0.0)
    """uncertainty penalties; 0 is Off2OnRL; all betas x seeds run as one vmapped program"""
    seeds: int = 1
    """seeds per beta"""
    epochs: int = 200
    """fine-tuning epochs"""
    env_steps_per_epoch: int = 1000
    """online environment steps collected per epoch and run"""
    updates_per_epoch: int = 1000
    """gradient updates per epoch and run"""
    first_epoch_multiplier: int = 10
    """the first epoch runs this many times `updates_per_epoch` updates (official code)"""
    reset_each_epoch: bool = True
    """each epoch's collection starts fresh episodes, the one still running at its end cut there
    and bootstrapped (Off2OnRL's rlkit path collector); false: episodes run on across epochs"""
    batch_size: int = 256
    """transitions per update"""
    density_batch_size: int = 256
    """offline and online transitions per density-ratio update"""
    sampling: Sampling = "balanced"
    """replay: balanced (density-ratio priorities, Off2OnRL), uniform over both, or symmetric halves"""
    init_online_fraction: float = 0.5
    """share of the replay's sampling mass the online data start with"""
    temperature: float = 5.0
    """temperature of the density-ratio priorities"""
    density_init: InitScheme = "torch"
    """the density-ratio net's hidden kernels at the start: torch U(+-1/sqrt(fan_in)), or rlkit
    Off2OnRL's own (its first layer U(+-1/16); docs/implementation.md)"""
    target: Literal["member", "ensemble"] = "member"
    """each member's own target Q (member) or the ensemble's mean target (ensemble)"""
    lr: float = 3e-4
    """learning rate of actor, critics, temperature and density net"""
    gamma: float = 0.99
    """discount"""
    tau: float = 5e-3
    """target networks' soft-update rate"""
    init_alpha: float = 1.0
    """initial SAC temperature"""
    precision: Precision = "default"
    """matmul precision of the networks: default (JAX's: TF32 on GPUs), float32, bfloat16
    (bfloat16 products, float32 accumulation, parameters and optimiser states),
    bfloat16-activations or float16-activations (bfloat16 / float16 hidden layers too;
    upq_jax.networks)"""
    online_capacity: int | None = None
    """online ring size (default: every online step of the run)"""
    eval_every: int = 1
    """evaluate after every k epochs and the last (played during the next epoch's collection)"""
    eval_episodes: int = 5
    """episodes per evaluation after each epoch (deterministic ensemble policy; Off2OnRL's 5000
    evaluation steps an epoch are about 5 episodes)"""
    final_eval_episodes: int = 10
    """episodes of the final policy's evaluation"""
    eval_on: Literal["auto", "collect", "train", "host"] = "auto"
    """where evaluations run: "collect" plays them in the collection scan on the training
    device; "train" in the training scan, one env step per update (the mujoco backend's physics
    on the host beside the update); "host" on the host CPU in a worker thread while the
    accelerator trains (mujoco backend only); "auto" is train for sweeps of 16+ runs beside an
    accelerator with the mujoco backend, else collect (see `pipeline.eval_site`)"""
    ckpt_every: int = 10
    """checkpoint after every k epochs and the last"""
    schedule: Literal["sequential", "staggered"] = "sequential"
    """sequential: every run collects an epoch, then trains on it, all at once; staggered: the
    runs in two halves half an epoch apart, one half's collection (its physics on the host)
    beside the other half's updates, each run's sequence unchanged (an even number of runs, one
    device, evaluation in the training scan; upq_jax.training.stagger)"""
    backend: Backend = DEFAULT_BACKEND
    """environment backend for collection and evaluation"""
    seed: int = 0
    """base seed of the runs' random streams (each run folds its seed index into it)"""


TASK_SETTINGS: dict[tuple[str, str], dict[str, dict[str, object]]] = {
    # The pretraining seed only. Seed 0's CQL pretraining diverges on the generated dataset: one
    # agent's mean Q on the data's actions passes the bound near epoch 87 (at TF32 and at
    # float16-activations); seed 1's four agents train through 1000 epochs (docs/results.md,
    # experiments/results/cql_settings/walker2d-medium-replay.json).
    ("paper", "walker2d-medium-replay"): {"pretrain": {"seed": 1}},
    # The official CQL code's 3 x 256 networks (actor and critics; fine-tuning keeps them). At
    # 2 x 256 an agent's Q passes the bound 75-100 epochs in, at every variant tried (seeds 0
    # and 1, min-q-weight 10, log-std floor -5); at 3 x 256 the agents' Q on the data peaks at
    # 99-186 and is 82-94 at epoch 200, and the ensemble returns 312-322 from epoch 100 on
    # (docs/results.md, experiments/results/cql_settings/hopper-random.json).
    ("paper", "hopper-random"): {"pretrain": {"hidden": (256, 256, 256)}},
}
"""(preset, task) -> {"data" | "pretrain" | "finetune": {field: value}}: where a preset's
defaults differ for one task"""


def describe_task_settings(preset: str | None = None) -> list[str]:
    """`TASK_SETTINGS` as lines "task: section.field=value, ..." (of one preset's, or of all,
    then "task (preset): ...")."""
    return [f"{task}{'' if preset else f' ({name})'}: "
            + ", ".join(f"{section}.{k}={v}" for section, fields in sections.items() for k, v in fields.items())
            for (name, task), sections in TASK_SETTINGS.items() if preset in (None, name)]


def preset(name: str, task: str | None = None) -> tuple[DataConfig, PretrainConfig, FinetuneConfig]:
    """Default configs of a preset (for `task`, "env-kind" as `upq_jax.envs.parse_task` names it,
    with its `TASK_SETTINGS`); unknown names raise a one-line ValueError."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}")
    data, pre, fine = DataConfig(), PretrainConfig(), FinetuneConfig()
    if name == "quick":
        data.size = 100_000
        pre = dataclasses.replace(pre, epochs=10, steps_per_epoch=500, hidden=(128, 128), batch_size=128,
                                  num_random=4, bc_steps=1_000, eval_every=5, ckpt_every=5, eval_episodes=5)
        fine = dataclasses.replace(fine, epochs=10, env_steps_per_epoch=500, updates_per_epoch=500,
                                   first_epoch_multiplier=1, batch_size=128, density_batch_size=128,
                                   eval_episodes=5, final_eval_episodes=5, ckpt_every=5)
    elif name == "test":
        data.size = 4_000
        pre = dataclasses.replace(pre, n_agents=2, epochs=2, steps_per_epoch=20, batch_size=32,
                                  hidden=(32, 32), num_random=2, bc_steps=10, eval_every=2,
                                  eval_episodes=2, ckpt_every=1)
        fine = dataclasses.replace(fine, betas=(0.01, 0.0), epochs=2, env_steps_per_epoch=50,
                                   updates_per_epoch=20, first_epoch_multiplier=2, batch_size=32,
                                   density_batch_size=32, eval_episodes=2, final_eval_episodes=2, ckpt_every=1)
    own = TASK_SETTINGS.get((name, task), {})
    data, pre, fine = (dataclasses.replace(cfg, **own.get(section, {}))
                       for section, cfg in (("data", data), ("pretrain", pre), ("finetune", fine)))
    return data, pre, fine


_POSITIVE = ">= 1"
# field -> (valid?, what is valid); one table for every config (fields mean the same everywhere)
_RULES = {
    **{f: (lambda v: v >= 1, _POSITIVE) for f in (
        "n_agents", "epochs", "steps_per_epoch", "batch_size", "num_random", "eval_every", "eval_episodes",
        "final_eval_episodes",
        "ckpt_every", "seeds", "env_steps_per_epoch", "updates_per_epoch", "first_epoch_multiplier",
        "density_batch_size")},
    "size": (lambda v: v is None or v >= 1, ">= 1 (or unset for D4RL's size)"),
    "online_capacity": (lambda v: v is None or v >= 1, ">= 1 (or unset for every online step)"),
    "hidden": (lambda v: len(v) >= 1 and all(h >= 1 for h in v), "one or more layer widths >= 1"),
    "bc_steps": (lambda v: v >= 0, ">= 0"),
    "min_q_weight": (lambda v: v >= 0, ">= 0"),
    "log_std_min": (lambda v: v < 2.0, "below 2 (the log std's ceiling)"),
    "q_limit": (lambda v: v == 0 or v >= 1, "0 (no limit) or >= 1 (the bound's multiple)"),
    "betas": (lambda v: len(v) >= 1 and all(b >= 0 for b in v), "one or more values >= 0"),
    "init_online_fraction": (lambda v: 0 < v < 1, "in (0, 1)"),
    "gamma": (lambda v: 0 <= v < 1, "in [0, 1)"),
    "tau": (lambda v: 0 < v <= 1, "in (0, 1]"),
    **{f: (lambda v: v > 0, "> 0") for f in (
        "actor_lr", "critic_lr", "lr", "temperature", "init_alpha", "lagrange_threshold")},
}


def validate(section: str, cfg) -> None:
    """One-line ValueError naming the command-line flag of the first invalid field of `cfg`."""
    for f in dataclasses.fields(cfg):
        rule = _RULES.get(f.name)
        value = getattr(cfg, f.name)
        if rule is not None and not rule[0](value):
            flag = f"--{section}.{f.name.replace('_', '-')}"
            raise ValueError(f"{flag} must be {rule[1]}, got {value!r}")


def check_schedule(cfg: FinetuneConfig) -> None:
    """One-line ValueError where the fine-tuning schedule cannot run these settings."""
    if cfg.schedule not in ("sequential", "staggered"):
        raise ValueError(f"--finetune.schedule must be sequential or staggered, got {cfg.schedule!r}")
    if cfg.schedule == "sequential":
        return
    runs = cfg.seeds * len(cfg.betas)
    if runs % 2:
        raise ValueError(f"--finetune.schedule staggered pairs the runs: it needs an even number of runs, got {runs} "
                         f"({cfg.seeds} seeds x {len(cfg.betas)} betas); use --finetune.schedule sequential")
    if cfg.eval_on in ("collect", "host"):
        raise ValueError(f"--finetune.schedule staggered evaluates in the training scan: --finetune.eval-on must be "
                         f"auto or train, got {cfg.eval_on}")
    if cfg.env_steps_per_epoch > cfg.updates_per_epoch:
        raise ValueError(f"--finetune.schedule staggered collects beside the updates: --finetune.env-steps-per-epoch "
                         f"({cfg.env_steps_per_epoch}) must not exceed --finetune.updates-per-epoch "
                         f"({cfg.updates_per_epoch})")


def to_dict(cfg) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


UNHASHED = ("eval_on", "ckpt_every", "q_limit")
"""fields that change neither the learning nor any stored result's meaning: a stage resumes
under a new value (the fingerprint ignores them)"""

HASHED_UNLESS_AS_BEFORE = {"schedule": "sequential", "reset_each_epoch": False, "log_std_min": -20.0,
                           "normalize_obs": False, "density_init": "torch", "net_init": "torch"}
"""fields added after stages existed -> the behaviour those stages had: hashed only where they
differ from it, so a stage made before keeps its fingerprint (the schedule changes what a
checkpoint holds, reset_each_epoch what a run collects, log_std_min what CQL's actor samples,
normalize_obs what the networks see, density_init and net_init where the networks start); a
config.json without one of them had its value"""


def settings_differences(there: dict, here: dict) -> dict[str, tuple]:
    """The fields in which two stage sections of config.json differ (dicts as config.json holds
    them): field -> (there, here), every field compared but `UNHASHED`'s (they change neither
    what is learned nor what a result means); a field one side lacks (added after it was
    written) had its `HASHED_UNLESS_AS_BEFORE` value."""
    keys = set(there) | set(here)
    before = {k: v for k, v in HASHED_UNLESS_AS_BEFORE.items() if k in keys}
    a, b = {**before, **there}, {**before, **here}
    return {k: (a.get(k), b.get(k)) for k in sorted(keys) if a.get(k) != b.get(k) and k not in UNHASHED}


def fingerprint(*parts) -> str:
    """A short stable hash of configs and plain values (what makes a cached stage reusable)."""
    def hashed(p):
        return {k: v for k, v in to_dict(p).items()
                if k not in UNHASHED and (k not in HASHED_UNLESS_AS_BEFORE or v != HASHED_UNLESS_AS_BEFORE[k])}

    blob = json.dumps([hashed(p) if dataclasses.is_dataclass(p) else p for p in parts],
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]

"""`python -m upq_jax <command>`: data, pretrain, finetune, run, bench, tasks.

Every user error (unknown task or preset, a bad dataset file, an unwritable folder, a missing
GPU, a diverged run) ends with one line on stderr and exit status 2, before anything is written
where it can be found first; ``--debug`` (or ``UPQ_JAX_DEBUG=1``) re-raises it with its traceback.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Literal

import tyro

from upq_jax import config as C
from upq_jax.envs.registry import parse_task
from upq_jax.version import __version__

COMMANDS = {
    "tasks": "list the tasks, environments and where datasets are looked for",
    "data": "resolve or generate offline datasets and report their statistics",
    "pretrain": "pretrain N CQL agents offline (stages: data, pretrain)",
    "finetune": "fine-tune the ensemble online with UPQ / Off2OnRL (stages: data, pretrain, finetune)",
    "run": "the whole pipeline: data, pretrain, finetune, report (table + curves)",
    "bench": "benchmarks (update, env, pretrain, finetune, data); JSON output",
}


@dataclasses.dataclass
class RunArgs:
    """Run the pipeline into a results folder; stages already done there are skipped."""

    task: str = "walker2d-medium-replay"
    """a D4RL task, e.g. walker2d-medium-replay, hopper-medium, halfcheetah-random"""
    preset: str = "paper"
    """paper | quick (minutes on a CPU; not comparable to the paper) | test (tiny, for CI)"""
    out: Path | None = None
    """results folder (default results/<task>/<preset>)"""
    force: bool = False
    """redo stages whose config changed (deletes their old results)"""
    device: Literal["auto", "cpu", "gpu"] = "auto"
    """require a device kind; 'gpu' fails clearly when JAX sees none"""
    progress: bool = True
    """progress bars with an ETA per stage (--no-progress: log lines only)"""
    debug: bool = False
    """re-raise an error with its traceback instead of the one-line message (also UPQ_JAX_DEBUG=1)"""
    log: tyro.conf.UseAppendAction[tuple[C.LogKind, ...]] = ("csv",)
    """per-epoch metrics of every run besides metrics.jsonl: csv (metrics.csv; on unless none), tensorboard, wandb"""
    wandb: C.WandbConfig = dataclasses.field(default_factory=C.WandbConfig)
    ensemble: Path | None = None
    """(finetune, run) start from this ensemble, not pretraining: a file, or a task with a shipped one (see `tasks`)"""
    pretrained_from: Path | None = None
    """(finetune, run) take the pretraining stage from this published results folder and its shipped
    ensemble (e.g. experiments/results/hopper-medium) instead of running it; its pretraining settings
    and data must be this run's"""
    compile_ahead: Literal["auto", "yes", "no"] = "auto"
    """(run, finetune) compile the fine-tuning programs while the pretraining trains: auto (where an
    accelerator trains), yes or no"""
    data: C.DataConfig = dataclasses.field(default_factory=C.DataConfig)
    pretrain: C.PretrainConfig = dataclasses.field(default_factory=C.PretrainConfig)
    finetune: C.FinetuneConfig = dataclasses.field(default_factory=C.FinetuneConfig)


def _from_argv(argv: list[str], option: str, default: str | None) -> str | None:
    """The value of ``--option V`` or ``--option=V`` in argv (the last one), else `default`."""
    value = default
    for i, a in enumerate(argv):
        if a == option and i + 1 < len(argv):
            value = argv[i + 1]
        elif a.startswith(option + "="):
            value = a.split("=", 1)[1]
    return value


def _preset_from_argv(argv: list[str]) -> tuple[str, str | None]:
    """(preset, its task as "env-kind") of argv, so that the defaults are that task's
    (`config.TASK_SETTINGS`); the task None where argv names none or an invalid one (tyro and
    the pipeline report that)."""
    name, task = _from_argv(argv, "--preset", "paper"), _from_argv(argv, "--task", None)
    try:
        env, kind = parse_task(task) if task is not None else (None, None)
    except ValueError:
        env = kind = None
    return name, (f"{env}-{kind}" if kind is not None else None)


def _check_device(kind: str) -> None:
    import jax

    if kind == "gpu" and jax.default_backend() != "gpu":
        raise ValueError(
            f"--device gpu was requested but JAX sees only {jax.default_backend()} devices "
            "(install the cuda extra: pip install -e .[cuda]); use --device auto or cpu"
        )


def parse_run_args(cmd: str, argv: list[str]) -> RunArgs:
    """The settings `python -m upq_jax CMD ARGV...` would run with (CMD: pretrain, finetune or
    run): the preset's defaults for the task, then argv's options; a bad option exits as tyro does."""
    data, pre, fine = C.preset(*_preset_from_argv(argv))
    default = RunArgs(data=data, pretrain=pre, finetune=fine)
    args = tyro.cli(RunArgs, args=argv, default=default, prog=f"python -m upq_jax {cmd}",
                    description=COMMANDS[cmd])
    C.preset(args.preset)  # validates the name
    return args


def _pipeline(cmd: str, argv: list[str]) -> int:
    from upq_jax import pipeline as P

    args = parse_run_args(cmd, argv)
    env, kind = parse_task(args.task)
    if kind is None:
        raise ValueError(f"task {args.task!r} names an environment but no dataset; e.g. {env}-medium-replay")
    task = f"{env}-{kind}"
    _check_device(args.device)
    for name, value in (("--ensemble", args.ensemble), ("--pretrained-from", args.pretrained_from)):
        if cmd == "pretrain" and value is not None:
            raise ValueError(f"{name} applies to finetune and run (they start from it instead of pretraining); "
                             "pretrain always trains its own ensemble")
    if args.ensemble is not None and args.pretrained_from is not None:
        raise ValueError("--ensemble and --pretrained-from both replace pretraining; give one of them")
    st = P.Stages(task, args.preset, args.data, args.pretrain, args.finetune,
                  args.out or P.default_out(task, args.preset), args.force, args.progress, args.log, args.wandb,
                  compile_ahead={"auto": None, "yes": True, "no": False}[args.compile_ahead])
    upto = {"pretrain": "pretrain", "finetune": "finetune", "run": "report"}[cmd]
    from upq_jax.pipeline.ensembles import resolve_ensemble

    ensemble = resolve_ensemble(args.ensemble) if args.ensemble is not None else None
    if ensemble is None:
        P.check_data(st)  # a missing dataset fails before the timing below
        notice = cpu_notice(st) if args.pretrained_from is None else None  # a notice of pretraining's cost
        if notice is not None:
            print(notice)
    P.run_all(st, upto=upto, ensemble=ensemble, pretrained_from=args.pretrained_from)
    return 0


CPU_NOTICE_UPDATES = 1_000_000
"""pretraining of at least this many agent-updates on a machine without GPU gets the time notice"""


def cpu_notice(st, steps: int = 5) -> str | None:
    """On a machine whose JAX sees no GPU, a pretraining of `CPU_NOTICE_UPDATES` or more
    agent-updates (the paper preset: 4 x 1M) not yet done in the results folder: one line saying
    how long it will take here, from a timing of `steps` CQL updates of its agents, and how to
    run the quick preset instead. None otherwise."""
    import jax

    cfg = st.pretrain
    total = cfg.epochs * cfg.steps_per_epoch
    if jax.default_backend() != "cpu" or cfg.n_agents * total < CPU_NOTICE_UPDATES or (
            st.out / "pretrain" / "done.json").exists():
        return None
    from upq_jax.bench.training import bench_pretrain
    from upq_jax.envs import parse_task

    (rec,) = bench_pretrain(n_agents=(cfg.n_agents,), steps=steps, batch=cfg.batch_size, hidden=cfg.hidden,
                            env_name=parse_task(st.task)[0], size=10_000, repeats=1)
    per_update = rec["seconds_per_epoch"] / steps
    hours = per_update * total / 3600
    took = f"{hours / 24:.1f} days" if hours >= 48 else f"{hours:.1f} hours"
    fine = st.finetune
    return (f"[{st.preset}] no GPU: pretraining {cfg.n_agents} CQL agents x {total:,} updates takes about {took} "
            f"on this machine ({jax.devices()[0].device_kind}, {os.cpu_count()} cores; {per_update:.3f} s per update "
            f"of the {cfg.n_agents} agents, timed now), fine-tuning {len(fine.betas) * fine.seeds} runs x "
            f"{fine.epochs * fine.updates_per_epoch:,} updates on top; `make run PRESET=quick` (--preset quick) "
            "takes about 7 minutes on a 2-core CPU (NOT comparable to the paper)")


@dataclasses.dataclass
class DataArgs:
    """Resolve (or generate) datasets and print their statistics."""

    tasks: tyro.conf.Positional[tuple[str, ...]] = ()
    """tasks to build, e.g. hopper-medium walker2d-medium-replay"""
    all: bool = False
    """all 12 paper tasks (and the expert datasets they need)"""
    size: int | None = None
    """transitions per generated dataset (default: D4RL's sizes)"""
    source: C.DataSource = "auto"
    """auto: D4RL folder, then Minari, then generated; d4rl / minari: that one or fail; generated: generated only"""
    backend: C.Backend = C.DEFAULT_BACKEND
    """environment backend for generation"""
    seed: int = 0
    """seed of a generated dataset's rollouts"""
    json_out: Path | None = None
    """also write the statistics as JSON here"""


def _data(argv: list[str]) -> int:
    from upq_jax import pipeline as P
    from upq_jax.envs import TASKS

    args = tyro.cli(DataArgs, args=argv, prog="python -m upq_jax data", description=COMMANDS["data"])
    tasks = list(TASKS) if args.all else list(args.tasks)
    if not tasks:
        raise ValueError("name at least one task (e.g. `data hopper-medium`) or pass --all")
    rows = []
    for task in tasks:
        st = P.Stages(task, "data", C.DataConfig(size=args.size, source=args.source, backend=args.backend,
                                                  seed=args.seed), C.PretrainConfig(), C.FinetuneConfig(), Path("."))
        P.check_data(st)
        _, info = P.resolve(st)
        rows.append(dataclasses.asdict(info))
    print(P.format_datasets(rows))
    if args.json_out:
        from upq_jax.checkpoint import write_json

        write_json(args.json_out, rows)
    return 0


@dataclasses.dataclass
class BenchArgs:
    """Run benchmarks and write their JSON records."""

    what: tyro.conf.Positional[Literal["update", "env", "pretrain", "finetune", "data", "all"]] = "all"
    """which benchmark"""
    out: Path = Path("bench.json")
    """where the JSON records go"""
    small: bool | None = None
    """small sizes (figures then say so); default: small without a GPU, full sizes with one"""


def _bench(argv: list[str]) -> int:
    from upq_jax import bench

    args = tyro.cli(BenchArgs, args=argv, prog="python -m upq_jax bench", description=COMMANDS["bench"])
    records = bench.run(args.what, small=args.small)
    from upq_jax.checkpoint import write_json

    write_json(args.out, records)
    for r in records:
        print(json.dumps({k: v for k, v in r.items() if k != "times"}))
    print(f"wrote {args.out}")
    return 0


def _tasks(argv: list[str]) -> int:
    from upq_jax.data import default_paths
    from upq_jax.envs import ENV_NAMES, TASKS

    if argv:
        raise ValueError(f"tasks takes no arguments, got {' '.join(argv)}")
    print("environments: " + ", ".join(ENV_NAMES))
    print("paper tasks:  " + ", ".join(TASKS))
    for name, path in default_paths().items():
        print(f"{name:8s} datasets: {path}")
    from upq_jax.pipeline.ensembles import describe_available, ensemble_dir

    print(f"pretrained ensembles: {describe_available()} (finetune --ensemble TASK looks in {ensemble_dir()})")
    print("a preset's own settings for one task (upq_jax.config.TASK_SETTINGS gives the reasons): "
          + ("; ".join(C.describe_task_settings()) or "none"))
    return 0


def _usage() -> str:
    lines = ["usage: python -m upq_jax [--version] [--debug] <command> [options]   (<command> --help for its options)",
             ""]
    lines += [f"  {name:9s} {text}" for name, text in COMMANDS.items()]
    lines += ["", "  --debug (or UPQ_JAX_DEBUG=1) re-raises errors with their traceback instead of one line"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = os.environ.get("UPQ_JAX_DEBUG", "") not in ("", "0")
    while argv and argv[0] in ("--debug", "--version"):
        if argv.pop(0) == "--version":
            print(f"upq_jax {__version__}")
            return 0
        debug = True
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    cmd, rest = argv[0], argv[1:]
    debug = debug or "--debug" in rest
    if cmd not in ("pretrain", "finetune", "run"):  # only the pipeline's commands take it as an option
        rest = [a for a in rest if a != "--debug"]
    if cmd not in COMMANDS:
        print(f"error: unknown command {cmd!r}; valid commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    from upq_jax.compile_cache import enable_compilation_cache
    from upq_jax.training.runner import Interrupted, TrainingDiverged

    enable_compilation_cache()

    handlers = {"tasks": _tasks, "data": _data, "bench": _bench}
    try:
        if cmd in handlers:
            return handlers[cmd](rest)
        return _pipeline(cmd, rest)
    except Interrupted as e:
        print(f"stopped: {e}", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, ImportError, TrainingDiverged) as e:
        if debug:
            raise
        print(f"error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

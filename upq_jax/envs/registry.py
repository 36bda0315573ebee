"""Task table: environment names, D4RL dataset kinds, the 12 paper tasks, normalised scores."""

from __future__ import annotations

import re

ENV_NAMES = ("halfcheetah", "hopper", "walker2d")
DATASET_KINDS = ("random", "medium", "medium-replay", "medium-expert", "expert")
PAPER_KINDS = ("random", "medium", "medium-replay", "medium-expert")
# UPQ Table 1 order: kind-major, environments alphabetical within a kind.
TASKS = tuple(f"{env}-{kind}" for kind in PAPER_KINDS for env in ENV_NAMES)

# D4RL reference returns (random, expert).
REF_SCORES = {
    "hopper": (-20.272305, 3234.3),
    "walker2d": (1.629008, 4592.3),
    "halfcheetah": (-280.178953, 12135.0),
}

# (obs_dim, action_dim) of each environment (gym v3's observation and action spaces).
ENV_DIMS = {"halfcheetah": (17, 6), "hopper": (11, 3), "walker2d": (17, 6)}

# D4RL v2 transition counts: medium-replay is the behaviour SAC's replay buffer up to the step at
# which the medium policy was taken; medium-expert is medium followed by expert.
D4RL_SIZES = {"random": 1_000_000, "medium": 1_000_000, "expert": 1_000_000}
REPLAY_SIZES = {"halfcheetah": 202_000, "hopper": 402_000, "walker2d": 302_000}

# Per-episode return means of the D4RL v2 files (TFDS catalog and Decision Transformer's
# preprocessing of the same files; experiments/results/d4rl_stats.md has the sources); the
# generated datasets are compared with these. No figure is published for random / medium-expert.
D4RL_RETURN_MEANS = {
    "halfcheetah-medium": 4770.33, "hopper-medium": 1422.06, "walker2d-medium": 2852.09,
    "halfcheetah-medium-replay": 3093.29, "hopper-medium-replay": 467.30, "walker2d-medium-replay": 682.70,
    "halfcheetah-expert": 10656.43, "hopper-expert": 3511.36, "walker2d-expert": 4920.51,
}

_VALID = ENV_NAMES + tuple(f"{e}-{k}" for e in ENV_NAMES for k in DATASET_KINDS)


def parse_task(name: str) -> tuple[str, str | None]:
    """'walker2d_medium_replay-v2' -> ('walker2d', 'medium-replay'); 'Hopper' -> ('hopper', None).

    Case-insensitive; '_' may stand for '-'; a trailing '-vN' is ignored. Unknown -> ValueError.
    """
    s = re.sub(r"-v\d+$", "", str(name).strip().lower().replace("_", "-"))
    s = s.replace("half-cheetah", "halfcheetah")
    for env in ENV_NAMES:
        if s == env:
            return env, None
        if s.startswith(env + "-") and s[len(env) + 1 :] in DATASET_KINDS:
            return env, s[len(env) + 1 :]
    raise ValueError(f"unknown task {name!r}; valid names (optional '-v2' suffix, '_' for '-'): " + ", ".join(_VALID))


def normalized_score(env_name: str, returns):
    """D4RL score 100 * (R - random) / (expert - random); `returns` float, numpy or jax."""
    lo, hi = REF_SCORES[parse_task(env_name)[0]]
    return 100.0 * (returns - lo) / (hi - lo)


def env_dims(name: str) -> tuple[int, int]:
    """(obs_dim, action_dim) of an environment or task name."""
    return ENV_DIMS[parse_task(name)[0]]


def dataset_size(env_name: str, kind: str) -> int:
    """D4RL's transition count: 1M (random / medium / expert), medium-replay per environment
    (202k / 402k / 302k), medium-expert 2M."""
    env_name = parse_task(env_name)[0]
    if kind == "medium-expert":
        return D4RL_SIZES["medium"] + D4RL_SIZES["expert"]
    if kind == "medium-replay":
        return REPLAY_SIZES[env_name]
    return D4RL_SIZES[kind]

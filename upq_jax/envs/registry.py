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

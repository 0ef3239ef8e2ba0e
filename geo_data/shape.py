"""A replay buffer's shape — size, episodes, how many end at the time limit, the spread of episode returns —
beside D4RL's known facts, to judge a regeneration rule by the data it makes (never by what trains on it)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geo_data.scores import normalized_score, task_family
from geo_data.transitions import Transitions


@dataclass(frozen=True)
class Shape:
    name: str
    transitions: int
    episodes: int
    time_limit_share: float | None  # episodes ended by the time limit, not a fall (None: not known)
    return_mean: float
    return_median: float | None
    return_p90: float | None
    return_max: float
    max_normalised: float | None


# D4RL's medium-replay-v2 files (docs/design.md's sources: TFDS metadata, a printed run of Decision
# Transformer's download script). Their median, p90 and time-limit share are not published.
D4RL = {
    "hopper": Shape("hopper-medium-replay-v2", 402_000, 2_041, None, 467.3, None, None, 3_192.9, 98.7),
    "walker2d": Shape("walker2d-medium-replay-v2", 302_000, 1_093, None, 682.7, None, None, 4_132.0, 90.0),
    "halfcheetah": Shape("halfcheetah-medium-replay-v2", 202_000, 202, 1.0, 3_093.3, None, None, 4_985.1, 42.4),
}


def shape(data: Transitions, steps: int | None = None) -> Shape:
    """The buffer's shape, or that of its first `steps` rows: the buffer SAC would have left had it stopped there
    (the episode running at the cut counts as one that ended at a time limit, as the generator marks it)."""
    n = len(data) if steps is None else min(int(steps), len(data))
    ends = data.episode_ends[:n].copy()
    ends[-1] = True
    time_limit = ends & ~data.terminals[:n]
    returns = np.add.reduceat(data.rewards[:n].astype(np.float64), np.concatenate([[0], np.flatnonzero(ends)[:-1] + 1]))
    family = task_family(data.name) or task_family(data.env_id)
    return Shape(
        name=data.name if steps is None else f"{data.name}[:{n:,}]",
        transitions=n,
        episodes=int(ends.sum()),
        time_limit_share=float(time_limit.sum() / ends.sum()),
        return_mean=float(returns.mean()),
        return_median=float(np.median(returns)),
        return_p90=float(np.percentile(returns, 90)),
        return_max=float(returns.max()),
        max_normalised=None if family is None else float(normalized_score(family, returns.max())),
    )


MATCHED = ("transitions", "episodes", "return_mean", "return_max")  # the facts D4RL publishes for every task


def mismatch(ours: Shape, d4rl: Shape) -> float:
    """Σ |ln(ours / D4RL's)| over MATCHED: 0 for D4RL's shape, each fact's relative miss weighted alike whichever
    side it falls (ln 2 for twice or half). The rule that picks the Table 1 buffer among a regeneration and its
    prefixes (docs/datasets.md), fixed before any training on them."""
    pairs = [(getattr(ours, f), getattr(d4rl, f)) for f in MATCHED]
    return sum(abs(np.log(a / b)) for a, b in pairs) if all(a > 0 and b > 0 for a, b in pairs) else float("inf")


def reference(s: Shape) -> Shape | None:
    """D4RL's shape for the task `s` is of, if known."""
    family = task_family(s.name.split("[")[0])
    return D4RL.get(family) if family else None


def markdown(shapes: list[Shape]) -> str:
    """The shapes as one markdown table, each with its mismatch to D4RL's."""
    cell = lambda v, fmt: "n/a" if v is None else format(v, fmt)  # noqa: E731
    rows = ["| buffer | transitions | episodes | time-limit ends | return mean / median / p90 / max | max, normalised "
            "| mismatch to D4RL |", "| --- | ---: | ---: | ---: | --- | ---: | ---: |"]
    for s in shapes:
        share = cell(None if s.time_limit_share is None else 100 * s.time_limit_share, ".1f")
        ref = reference(s)
        rows.append(f"| {s.name} | {s.transitions:,} | {s.episodes:,} | {share}{'' if share == 'n/a' else ' %'} | "
                    f"{s.return_mean:,.1f} / {cell(s.return_median, ',.1f')} / {cell(s.return_p90, ',.1f')} / {s.return_max:,.1f} | "
                    f"{cell(s.max_normalised, '.1f')} | {cell(None if ref is None else mismatch(s, ref), '.3f')} |")
    return "\n".join(rows)

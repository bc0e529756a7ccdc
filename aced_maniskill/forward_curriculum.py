"""The forward curriculum over the task's own start states (RFCL's second stage, Tao et al. 2024,
in the style of prioritised level replay): a pool of start seeds, each scored by how often its last
episodes succeeded, drawn with priority for the seeds at the edge of what the policy can do.

`start_seed_probs` is the rule as a pure function; `ForwardCurriculum` keeps its state (per-seed
history, staleness, its RNG) and goes in checkpoints.
"""

from typing import Optional, Sequence

import numpy as np

HISTORY = 5  # episodes per seed the score looks at
UNSOLVED, SOLVED, EDGE = 2, 1, 3  # scores: no success in the history / q >= 0.75 / in between
SOLVED_AT = 0.75


def seed_scores(history: np.ndarray) -> np.ndarray:
    """[P] scores of [P, HISTORY] success histories (1 success, 0 failure; a seed not yet played has
    an all-zero history, so it scores as unsolved). q is the fraction of successes."""
    q = np.asarray(history, dtype=np.float64).mean(1)
    return np.where(q == 0, UNSOLVED, np.where(q < SOLVED_AT, EDGE, SOLVED))


def rank_weights(values: np.ndarray, temperature: float) -> np.ndarray:
    """Normalised (1 / rank)^(1 / temperature), the highest value ranked first. Tied values share the
    rank of the last of them (RFCL's 'rankmin'): rank = the number of values at least as high, plus 1."""
    values = np.asarray(values, dtype=np.float64)
    # The count of values >= each one, by a sort (O(P log P); the pairwise comparison was O(P^2) a draw).
    at_least = len(values) - np.searchsorted(np.sort(values), values, side="left")
    weights = (1.0 / (at_least + 1)) ** (1.0 / temperature)
    return weights / weights.sum()


def start_seed_probs(history: np.ndarray, staleness: np.ndarray, temperature: float = 0.1,
                     staleness_coef: float = 0.1) -> np.ndarray:
    """[P] probabilities of drawing each pool seed next: the rank transform of the scores, mixed with
    weight `staleness_coef` with the same transform of the staleness (draws since the seed was last drawn)."""
    by_score = rank_weights(seed_scores(history), temperature)
    by_staleness = rank_weights(staleness, temperature)
    return (1 - staleness_coef) * by_score + staleness_coef * by_staleness


class ForwardCurriculum:
    """Start seeds for the envs on normal resets, drawn by `start_seed_probs` from `pool_seeds`."""

    def __init__(self, pool_seeds: Sequence[int], seed: int, temperature: float = 0.1, staleness_coef: float = 0.1):
        if len(pool_seeds) == 0:
            raise ValueError("the start pool needs at least one seed")
        self.pool_seeds = np.asarray(pool_seeds, dtype=np.int64)
        self.index = {int(s): i for i, s in enumerate(self.pool_seeds)}
        if len(self.index) != len(self.pool_seeds):
            raise ValueError("the start pool's seeds must be distinct")
        self.temperature, self.staleness_coef = temperature, staleness_coef
        self.history = np.zeros((len(self.pool_seeds), HISTORY), dtype=np.int8)  # oldest first
        self.staleness = np.zeros(len(self.pool_seeds), dtype=np.int64)
        self.rng = np.random.default_rng(seed)
        self.num_draws, self.num_recorded = 0, 0

    def probs(self) -> np.ndarray:
        return start_seed_probs(self.history, self.staleness, self.temperature, self.staleness_coef)

    def draw(self) -> int:
        """One start seed; every seed grows one draw staler, the drawn one starts again at 0."""
        return int(self.draw_many(1)[0])

    def draw_many(self, k: int) -> np.ndarray:
        """k start seeds, exactly as k calls of `draw()` would give them (the many envs of a GPU step that
        finish together): the scores are ranked once, since no episode is recorded between the draws; only
        the staleness, which every draw changes, is ranked again for each."""
        by_score = rank_weights(seed_scores(self.history), self.temperature)
        seeds = np.empty(k, dtype=np.int64)
        for j in range(k):
            by_staleness = rank_weights(self.staleness, self.temperature)
            p = (1 - self.staleness_coef) * by_score + self.staleness_coef * by_staleness
            i = int(self.rng.choice(len(self.pool_seeds), p=p))
            self.staleness += 1
            self.staleness[i] = 0
            seeds[j] = self.pool_seeds[i]
        self.num_draws += k
        return seeds

    def record(self, pool_seed: int, success: bool) -> None:
        """The outcome of an episode that started from `pool_seed`."""
        i = self.index[int(pool_seed)]
        self.history[i, :-1] = self.history[i, 1:]
        self.history[i, -1] = int(bool(success))
        self.num_recorded += 1

    def forget(self) -> None:
        """Clear every seed's history (its starts have changed, e.g. a resume that widens the spawn):
        every seed scores as not yet played again; staleness, the RNG and the counts go on."""
        self.history[:] = 0

    def stats(self) -> dict:
        """What the logs show: the score histogram, the fraction of the pool solved, and the sampling
        distribution's effective size (1 / sum p^2: the pool size when uniform, 1 when on one seed)."""
        scores, p = seed_scores(self.history), self.probs()
        return dict(solved_fraction=float((scores == SOLVED).mean()),
                    scores={name: int((scores == value).sum())
                            for name, value in (("unsolved", UNSOLVED), ("edge", EDGE), ("solved", SOLVED))},
                    effective_size=float(1.0 / (p**2).sum()), draws=self.num_draws, episodes=self.num_recorded)

    def state_dict(self) -> dict:
        return dict(pool_seeds=self.pool_seeds.copy(), history=self.history.copy(), staleness=self.staleness.copy(),
                    rng=self.rng.bit_generator.state, num_draws=self.num_draws, num_recorded=self.num_recorded)

    def load_state_dict(self, state: dict) -> None:
        if not np.array_equal(state["pool_seeds"], self.pool_seeds):
            raise ValueError("the checkpoint's start pool differs from this run's")
        self.history = np.asarray(state["history"], dtype=np.int8).copy()
        self.staleness = np.asarray(state["staleness"], dtype=np.int64).copy()
        self.rng.bit_generator.state = state["rng"]
        self.num_draws, self.num_recorded = state["num_draws"], state["num_recorded"]


def pool_seeds(first: int, size: int, reserved: Optional[Sequence[range]] = None) -> range:
    """The pool `first .. first + size - 1`; `reserved` ranges (evaluation seeds) must not overlap it."""
    if size < 1:
        raise ValueError(f"--start-pool-size must be at least 1, got {size}")
    pool = range(first, first + size)
    for r in reserved or ():
        if len(r) and pool.start < r.stop and r.start < pool.stop:
            raise ValueError(f"the start pool {pool.start}..{pool.stop - 1} overlaps the evaluation seeds "
                             f"{r.start}..{r.stop - 1}: choose another --start-pool-seed")
    return pool

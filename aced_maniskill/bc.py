"""Behaviour cloning warm start: maximise the log-likelihood of demo actions under the policy.

Large batches with early stopping on a held-out NLL make BC take seconds on a CPU instead of
the minutes that many small-batch epochs took, and stop before the std collapses onto the
training pairs.
"""

import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Optional

import torch
from tqdm import tqdm


@dataclass
class BCResult:
    epochs: int  # epochs run
    best_epoch: int  # epoch whose weights were kept (lowest held-out NLL)
    train_nll: list[float] = field(default_factory=list)  # mean NLL per epoch on the training pairs
    heldout_nll: list[float] = field(default_factory=list)  # NLL per epoch on the held-out pairs
    num_train: int = 0
    num_heldout: int = 0


def behaviour_cloning(
    log_prob: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    params: Iterable[torch.nn.Parameter],
    obs: torch.Tensor,
    actions: torch.Tensor,
    epochs: int,
    lr: float = 1e-3,
    batch_size: int = 512,
    heldout_fraction: float = 0.1,
    patience: int = 50,
    generator: Optional[torch.Generator] = None,
    progress: bool = True,
    on_epoch: Optional[Callable[[int, float, float], None]] = None,
) -> BCResult:
    """Adam on the negative log-likelihood -log pi(a | s) of the demo pairs (the paper's BC).

    `log_prob(obs, actions)` returns per-sample log-likelihoods. A random `heldout_fraction` of the
    pairs is kept out of training; after at most `epochs` epochs, or `patience` epochs without a
    lower held-out NLL (0: never stop early), the parameters of the best held-out epoch are restored.
    With no held-out pairs (heldout_fraction 0) all epochs run and the last weights are kept.
    """
    params = list(params)
    optimizer = torch.optim.Adam(params, lr=lr)
    n = len(obs)
    order = torch.randperm(n, generator=generator).to(obs.device)
    num_heldout = int(round(heldout_fraction * n)) if n > 1 else 0
    heldout, train = order[:num_heldout], order[num_heldout:]
    result = BCResult(epochs=0, best_epoch=-1, num_train=len(train), num_heldout=num_heldout)
    best, best_nll = None, float("inf")
    # disable=None: a bar only on a terminal (in a log file it is one long line of carriage returns).
    bar = tqdm(range(epochs), desc="BC", unit="epoch", disable=None if progress else True, leave=False)
    for epoch in bar:
        perm = train[torch.randperm(len(train), generator=generator).to(obs.device)]
        total = 0.0
        for start in range(0, len(perm), batch_size):
            idx = perm[start : start + batch_size]
            loss = -log_prob(obs[idx], actions[idx]).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += loss.item() * len(idx)
        result.train_nll.append(total / len(perm))
        result.epochs = epoch + 1
        if num_heldout:
            result.heldout_nll.append(mean_nll(log_prob, obs[heldout], actions[heldout]))
            if result.heldout_nll[-1] < best_nll:
                best_nll, result.best_epoch = result.heldout_nll[-1], epoch
                best = [p.detach().clone() for p in params]
            bar.set_postfix(train=f"{result.train_nll[-1]:.3f}", heldout=f"{result.heldout_nll[-1]:.3f}", refresh=False)
        if on_epoch is not None:
            on_epoch(epoch, result.train_nll[-1], result.heldout_nll[-1] if num_heldout else float("nan"))
        if num_heldout and patience and epoch - result.best_epoch >= patience:
            break
    bar.close()
    if best is not None:
        with torch.no_grad():
            for p, b in zip(params, best):
                p.copy_(b)
    else:
        result.best_epoch = result.epochs - 1
    return result


@torch.no_grad()
def mean_nll(log_prob: Callable, obs: torch.Tensor, actions: torch.Tensor) -> float:
    return float(-log_prob(obs, actions).mean())


def warm_start(log_prob: Callable, params, obs: torch.Tensor, actions: torch.Tensor, epochs: int, lr: float,
               batch_size: int, heldout: float, patience: int, writer, evaluate_policy: Callable[[], dict]) -> tuple[dict, dict]:
    """BC before RL (ppo_aced.py): the clone, its NLLs logged per epoch, then `evaluate_policy()`. Returns the
    summary's `bc` record and the evaluation."""
    nll_before = mean_nll(log_prob, obs, actions)
    start = time.time()
    bc = behaviour_cloning(
        log_prob, params, obs, actions, epochs, lr, batch_size, heldout, patience,
        on_epoch=lambda e, nll, held: (writer.add_scalar("bc/nll", nll, e), writer.add_scalar("bc/heldout_nll", held, e)),
    )
    seconds = time.time() - start
    result = evaluate_policy()
    record = dict(nll_before=nll_before, nll_after=bc.train_nll[bc.best_epoch],
                  heldout_nll=bc.heldout_nll[bc.best_epoch] if bc.heldout_nll else None,
                  epochs=bc.epochs, best_epoch=bc.best_epoch, seconds=seconds, **result)
    writer.add_scalar("bc/eval_success_rate", result["success_rate"], 0)
    print(f"BC: NLL {nll_before:.3f} -> {record['nll_after']:.3f} (held out: {record['heldout_nll']}), "
          f"epoch {bc.best_epoch + 1} of {bc.epochs} kept, {seconds:.1f} s; success {result['success_rate']:.0%} "
          f"on {result['num_episodes']} episodes from the true initial states", flush=True)
    return record, result

"""Behavior cloning (the paper's eq. 17): a recorded dataset into an mlp, mlp-fs or gpt2 policy run dir.

Training reads the dataset's train episodes straight from its memory-mapped shards: each batch
draws row indices and gathers their windows (:func:`opfor.policies.window_rows`, the same
padding rule the policy acts with), so the observations are never copied into memory whole.

- **Labels.** The MLP kinds predict the action of a window's last step. GPT-2 is trained the way
  sequence models are, and exactly the way it acts: a step's features depend on its window alone
  (:class:`~opfor.policies.networks.GPT2Base`: local attention, relative positions), so one causal
  pass over a run of ``sequence_steps`` consecutive steps of an episode, preceded by the
  ``frames - 1`` steps before them as context, gives *every* step of the run the prediction the
  policy makes at that step. Runs start on a grid with a random phase per episode and epoch, so
  each step is labelled once per epoch, at about ``1 + (frames - 1) / sequence_steps`` tokens a label
  instead of a window's ``frames``.
- **Value head.** Fitted by MSE to the discounted return-to-go of the recorded rewards
  (``gamma``), weighted by ``value_coef``, so PPO starts from a critic that knows the task. Its
  gradient stops at the shared base, which learns from the actions alone (the regression of
  noisy returns through the base cost accuracy). Returns are cut at an episode's end
  (truncated episodes are not bootstrapped).
- **Accuracy** is always measured the way the policy acts: the prediction from the window ending
  at each step (for GPT-2, through the same runs of steps, which give exactly that prediction).
  ``test_accuracy`` covers every step of the held-out test episodes (the paper's Table 4);
  ``train_accuracy`` the steps of a seeded sample of train episodes, about as many steps. After
  each epoch the steps of a fixed sample of test episodes, at least ``eval_steps`` of them, are
  scored.
- Per-epoch checkpoints (``RUN/checkpoint.pt``) make an interrupted clone resumable; TensorBoard
  logs go to ``RUN/tb``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from numba import njit
from torch.nn import functional as F

from opfor.arena import ArenaConfig
from opfor.data import Dataset, load_dataset, reloads_after_reload
from opfor.errors import OpforError
from opfor.policies import (
    OpforPolicy,
    PolicyConfig,
    Run,
    arena_differences,
    build_policy,
    check_spaces,
    save_run,
    window_rows,
)
from opfor.threads import use_torch_threads
from opfor.typedconfig import field

CHECKPOINT = "checkpoint.pt"


@dataclass(frozen=True)
class CloneConfig:
    """Training settings of ``opfor clone`` (the policy's shape is a PolicyConfig)."""

    epochs: int = field(10, "passes over the train episodes", min=1)
    batch_size: int = field(
        512, "labelled steps per batch (gpt2: batch_size // sequence_steps runs of steps)", min=1
    )
    lr: float = field(1e-3, "peak learning rate (Adam; linear warm-up, then cosine decay to 0)", min=0.0)
    warmup: float = field(
        0.02, "fraction of all batches spent warming the learning rate up", min=0.0, max=1.0
    )
    gamma: float = field(0.99, "discount of the returns the value head is fitted to", min=0.0, max=1.0)
    value_coef: float = field(0.5, "weight of the value loss beside the cross-entropy", min=0.0)
    seed: int = field(0, "seeds the initial weights and the order of the batches")
    sequence_steps: int = field(
        64,
        "gpt2: consecutive steps labelled by one causal pass (plus frames - 1 steps of context before them)",
        min=1,
    )
    eval_batch_size: int = field(2048, "windows per forward pass when measuring accuracy", min=1)
    eval_steps: int = field(
        20_000,
        "test steps scored after each epoch (those of a fixed sample of episodes; 0: all); "
        "the final score uses all",
        min=0,
    )

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict."""
        return dataclasses.asdict(self)


@njit(cache=True)
def _returns_to_go(rewards, first, gamma):  # pragma: no cover - compiled
    out = np.empty(len(rewards), np.float32)
    acc = 0.0
    for i in range(len(rewards) - 1, -1, -1):
        acc = rewards[i] + (gamma * acc if i + 1 < len(rewards) and first[i + 1] == first[i] else 0.0)
        out[i] = acc
    return out


class WindowSource:
    """A dataset's steps as windows, labels and returns, gathered per batch by global row index.

    Only per-step scalars live in memory (actions, returns, episode starts, labels: ~20 bytes a
    step); observations are read from the shards' memory maps.
    """

    def __init__(self, dataset: Dataset, frames: int, gamma: float):
        self.dataset = dataset
        self.frames = frames
        self.offsets = dataset.offsets
        n = dataset.num_steps
        self.first = np.empty(n, np.int64)
        for ref in dataset.episodes:
            lo = self.offsets[ref.shard]
            self.first[lo + ref.start : lo + ref.stop] = lo + ref.start
        # Plain ndarray views of the memory maps: still on disk, without np.memmap's per-index cost.
        self.obs = [np.asarray(shard.obs) for shard in dataset.shards]
        self.actions = dataset.column("actions").astype(np.int64)
        self.labels = dataset.column("label").astype(np.int64)
        self.returns = _returns_to_go(dataset.column("rewards").astype(np.float64), self.first, gamma)

    def rows(self, episodes: np.ndarray) -> np.ndarray:
        """Global rows of every step of these episodes."""
        return self.dataset.episode_rows(episodes)

    def windows(self, rows: np.ndarray) -> np.ndarray:
        """The windows ``(B, frames, D)`` ending at global ``rows`` (fastest when rows are sorted)."""
        rows = np.asarray(rows, np.int64)
        return self.gather(*window_rows(rows, self.first[rows], self.frames))

    def gather(self, idx: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Observations ``(B, T, D)`` at global rows ``idx`` (B, T), zeros where not ``valid``.

        Each line of ``idx`` lies in one episode (so one shard); invalid entries must still be a
        row of it (e.g. clamped). Fastest when the lines are sorted.
        """
        which = np.searchsorted(self.offsets, idx[:, -1], side="right") - 1
        order = None
        if len(idx) > 1 and np.any(which[1:] < which[:-1]):
            # Gather shard by shard, then restore the order with one integer scatter: boolean
            # masks per shard cost more than the gathering itself.
            order = np.argsort(which, kind="stable")
            idx, valid, which = idx[order], valid[order], which[order]
        bounds = np.flatnonzero(np.r_[True, which[1:] != which[:-1], True])
        b, t = idx.shape
        out = np.empty((b, t, self.dataset.observation_space.shape[0]), np.float32)
        for lo, hi in itertools.pairwise(bounds):
            shard = int(which[lo])
            rows = (idx[lo:hi] - self.offsets[shard]).ravel()
            out[lo:hi] = np.asarray(self.obs[shard][rows], dtype=np.float32).reshape(hi - lo, t, -1)
        out[~valid] = 0.0
        if order is None:
            return out
        restored = np.empty_like(out)
        restored[order] = out
        return restored

    def runs(self, rows: np.ndarray, steps: int, phase: np.ndarray | None = None) -> StepRuns:
        """``rows`` (sorted, a set of steps) grouped into runs of at most ``steps`` consecutive steps.

        Within an episode run boundaries fall where ``(step + phase) % steps == 0`` (``phase`` per
        row, constant within an episode; default 0). Each run's line starts ``frames - 1`` steps
        before the run's first possible step, so every step in it sees its whole window.
        """
        rows = np.asarray(rows, np.int64)
        first = self.first[rows]
        phase = np.zeros(len(rows), np.int64) if phase is None else phase
        grid = (rows - first + phase) // steps
        is_new = np.r_[True, (first[1:] != first[:-1]) | (grid[1:] != grid[:-1])]
        run_of = np.cumsum(is_new) - 1
        heads = np.flatnonzero(is_new)
        run_first = first[heads]
        # The first step each run may hold: its grid cell's start, not before the episode's.
        start = np.maximum(run_first + grid[heads] * steps - phase[heads], run_first)
        context = self.frames - 1
        idx = start[:, None] - context + np.arange(steps + context)[None, :]
        inside = idx >= run_first[:, None]
        clamped = np.clip(idx, 0, len(self.first) - 1)
        valid = inside & (self.first[clamped] == run_first[:, None])
        idx = np.where(valid, clamped, start[:, None])
        label = np.zeros(idx.shape, bool)
        label[run_of, rows - start[run_of] + context] = True
        return StepRuns(idx, valid, label)


@dataclass
class StepRuns:
    """Lines of consecutive steps ``idx`` (R, T) (global rows; ``valid`` False where there is no
    step of the episode), and which positions are the steps asked for (``label``)."""

    idx: np.ndarray
    valid: np.ndarray
    label: np.ndarray

    def __len__(self) -> int:
        return len(self.idx)

    def select(self, which) -> StepRuns:
        """The runs ``which`` (indices or a slice)."""
        return StepRuns(self.idx[which], self.valid[which], self.label[which])


@dataclass
class Batch:
    """One training batch: windows and, per position, label, return and whether it is trained on."""

    windows: torch.Tensor  # (B, T_in, D); the labels are those of the last T positions
    actions: torch.Tensor  # (B, T)
    returns: torch.Tensor  # (B, T)
    mask: torch.Tensor  # (B, T) bool
    rows: np.ndarray | None = None  # (B, T) global dataset row of each position

    @property
    def samples(self) -> int:
        """Labelled steps in the batch."""
        return int(self.mask.sum())


def epoch_batches(
    source: WindowSource,
    train_rows: np.ndarray,
    sequence: bool,
    batch_size: int,
    rng: np.random.Generator,
    sequence_steps: int = 64,
) -> Iterator[Batch]:
    """One epoch's batches over ``train_rows``, every step labelled once, in a seeded random order.

    With ``sequence`` (gpt2) a batch is ``batch_size // sequence_steps`` runs of consecutive
    steps (:meth:`WindowSource.runs`, with a random phase per episode), each position labelled
    with its step's action where it is one of ``train_rows``.
    """
    if not sequence:
        order = rng.permutation(train_rows)
        for i in range(0, len(order), batch_size):
            # Sorted within the batch (the order inside a batch does not matter) for a fast gather.
            rows = np.sort(order[i : i + batch_size])
            yield Batch(
                torch.from_numpy(source.windows(rows)),
                torch.from_numpy(source.actions[rows][:, None]),
                torch.from_numpy(source.returns[rows][:, None]),
                torch.ones(len(rows), 1, dtype=torch.bool),
                rows[:, None],
            )
        return
    rows = np.sort(train_rows)
    # A row listed k times (a weighted DAgger round) is labelled in k runs: the copies are layers
    # of distinct rows, each grouped into runs of its own.
    copy = np.arange(len(rows)) - np.searchsorted(rows, rows)
    layers = []
    for k in range(int(copy.max(initial=-1)) + 1):
        layer = rows[copy == k]
        first = source.first[layer]
        starts = np.flatnonzero(np.r_[True, first[1:] != first[:-1]])
        lengths = np.diff(np.r_[starts, len(layer)])
        phase = np.repeat(rng.integers(0, sequence_steps, size=len(starts)), lengths)
        layers.append(source.runs(layer, sequence_steps, phase))
    runs = (
        layers[0]
        if len(layers) == 1
        else StepRuns(
            *(np.concatenate(c) for c in zip(*((r.idx, r.valid, r.label) for r in layers), strict=True))
        )
    )
    context = source.frames - 1
    order = rng.permutation(len(runs))
    per_batch = max(1, batch_size // sequence_steps)
    for i in range(0, len(order), per_batch):
        part = runs.select(np.sort(order[i : i + per_batch]))
        steps = part.idx[:, context:]  # the positions that may carry labels; before them, context
        yield Batch(
            torch.from_numpy(source.gather(part.idx, part.valid)),
            torch.from_numpy(source.actions[steps]),
            torch.from_numpy(source.returns[steps]),
            torch.from_numpy(part.label[:, context:]),
            steps,
        )


def batch_loss(
    policy: OpforPolicy,
    batch: Batch,
    value_coef: float,
    rule_mass: tuple[np.ndarray, float] | None = None,
    void: tuple[np.ndarray, int] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Total loss, cross-entropy, value MSE and correct predictions of one batch (all positions).

    ``rule_mass`` (per global row, the actions that break a rule there; a weight) adds, at the
    rows where some action breaks one, weight * -log pi(the actions that break none), summed and
    divided by the batch's labelled steps (a DAgger refit, :func:`opfor.dagger.rule_breaking`).
    ``void`` (per global row, whether action ``index`` is void there: :func:`opfor.dagger.reload_voided`)
    scores those rows on the other actions only, as the policy plays them (its choice of a void
    action is drawn again).
    """
    # The base learns from the actions alone: the returns of a noisy reward are mostly
    # unpredictable, and their regression gradient, flowing into the base, cost accuracy.
    logits, values = policy.sequence_outputs(
        batch.windows, value_through_base=False, last=batch.mask.shape[1]
    )
    m = batch.mask
    logits, values, actions, returns = logits[m], values[m], batch.actions[m], batch.returns[m]
    if void is not None:
        # A label that is itself the void action (a round's label after the policy's reload) stays
        # scored on every action: the play-time policy cannot take it, but masking it would be -inf.
        rows, index = void
        hide = torch.from_numpy(rows[batch.rows])[m] & (actions != index)
        logits = logits.clone()
        logits[hide, index] = float("-inf")
    ce = F.cross_entropy(logits, actions)
    vf = F.mse_loss(values, returns)
    correct = (logits.argmax(-1) == actions).sum()
    loss = ce + value_coef * vf
    if rule_mass is not None:
        breaking = torch.from_numpy(rule_mass[0][batch.rows])[m]
        risky = breaking.any(-1) & ~breaking.all(-1)
        if risky.any():
            z = logits[risky]
            kept = torch.logsumexp(z.masked_fill(breaking[risky], float("-inf")), -1) - torch.logsumexp(z, -1)
            loss = loss - rule_mass[1] * kept.sum() / len(actions)
    return loss, ce, vf, correct


@torch.inference_mode()
def predict_actions(
    policy: OpforPolicy, source: WindowSource, rows: np.ndarray, batch: int, run_steps: int = 256
) -> np.ndarray:
    """The policy's most probable action at each of ``rows``, from the window ending there.

    A gpt2 policy scores runs of up to ``run_steps`` consecutive rows in one pass each (the same
    prediction as its window's, at a token a step when the rows are whole episodes); ``batch``
    counts windows, or steps of runs.
    """
    was_training = policy.training
    policy.set_training_mode(False)
    rows = np.asarray(rows, np.int64)
    out = np.empty(len(rows), np.int64)
    if policy.policy_config.kind == "gpt2":
        order = np.argsort(rows, kind="stable")
        runs = source.runs(rows[order], run_steps)
        done = 0
        per_pass = max(1, batch // run_steps)
        for i in range(0, len(runs), per_pass):
            part = runs.select(slice(i, i + per_pass))
            windows = torch.from_numpy(source.gather(part.idx, part.valid))
            logits, _ = policy.sequence_outputs(windows, last=run_steps)
            picked = logits[torch.from_numpy(part.label[:, -run_steps:])].argmax(-1).numpy()
            out[order[done : done + len(picked)]] = picked
            done += len(picked)
    else:
        for i in range(0, len(rows), batch):
            r = rows[i : i + batch]
            logits, _ = policy.logits_and_values(torch.from_numpy(source.windows(r)))
            out[i : i + len(r)] = logits.argmax(-1).numpy()
    policy.set_training_mode(was_training)
    return out


def accuracy_report(
    policy: OpforPolicy, source: WindowSource, rows: np.ndarray, batch: int, label_names, action_names
) -> dict[str, Any]:
    """Accuracy over ``rows`` as the policy acts, overall and per behavior label and per action."""
    pred = predict_actions(policy, source, rows, batch)
    hit = pred == source.actions[rows]

    def by(keys: np.ndarray, names) -> dict[str, dict[str, float]]:
        return {
            str(names[k]): {"accuracy": float(hit[keys == k].mean()), "steps": int((keys == k).sum())}
            for k in np.unique(keys)
        }

    return {
        "accuracy": float(hit.mean()),
        "by_label": by(source.labels[rows], label_names),
        "by_action": by(source.actions[rows], action_names),
    }


def check_dataset(dataset: Dataset, arena: ArenaConfig | None = None) -> None:
    """Refuse a dataset whose spaces do not fit its arena, or that was recorded in another arena."""
    if not isinstance(dataset.action_space, spaces.Discrete):
        raise OpforError(
            f"{dataset.path}: holds demonstrations with continuous actions, not a recording of a behavior",
            hint="clone a dataset of `opfor record`; `opfor col train --demos DIR` trains on demonstrations",
        )
    obs = dataset.observation_space
    if len(obs.shape) != 1:
        raise OpforError(f"{dataset.path}: observations of shape {obs.shape} are not flat vectors")
    check_spaces(dataset.arena, obs.shape[0], int(dataset.action_space.n), "the dataset", str(dataset.path))
    if arena is not None and (diff := arena_differences(dataset.arena, arena)):
        raise OpforError(
            f"{dataset.path}: the dataset was recorded in arena '{dataset.arena.name}', not the one "
            f"asked for ('{arena.name}'); they differ in " + "; ".join(diff[:6]),
            hint="clone in the arena the data was recorded in, or record the behavior in the new arena",
        )


def _lr_factor(step: int, total: int, warmup: int) -> float:
    if step < warmup:
        return (step + 1) / warmup
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, total - warmup))))


def _identity(policy_cfg: PolicyConfig, cfg: CloneConfig, dataset: Dataset) -> dict[str, Any]:
    return {"policy": policy_cfg.to_dict(), "training": cfg.to_dict(), "dataset_sha256": dataset.sha256}


EpochHook = Callable[[dict[str, Any]], None]


def clone(
    dataset: Dataset | str | Path,
    out: str | Path,
    policy: PolicyConfig | str = "mlp",
    config: CloneConfig | None = None,
    *,
    arena: ArenaConfig | None = None,
    resume: bool = False,
    progress: bool = True,
    on_epoch: EpochHook | None = None,
    init: OpforPolicy | None = None,
    repeats: np.ndarray | None = None,
    extra_rows: np.ndarray | None = None,
    rule_mass: tuple[np.ndarray, float] | None = None,
    void: tuple[np.ndarray, int] | None = None,
    threads: int | None = None,
) -> Run:
    """Clone ``dataset`` (a path or a loaded Dataset) into a policy; writes and returns run dir ``out``.

    ``init`` starts from that policy's weights instead of fresh ones (a DAgger refit);
    ``repeats`` (one count per train episode, in ``dataset.train_episodes`` order) trains on each
    episode's steps that many times an epoch (a DAgger refit weighting its rounds; default once);
    ``extra_rows`` (global rows of train steps, a row listed k times trained on k more times an
    epoch) weights single steps (a DAgger refit's owed steps); ``rule_mass`` adds the rule-mass
    loss of :func:`batch_loss` (a DAgger refit's ``--dagger-rule-loss``).
    ``threads``: torch's CPU threads (default one, see :mod:`opfor.threads`; 0: every core).
    """
    use_torch_threads(threads)
    if isinstance(dataset, str | Path):
        dataset = load_dataset(dataset)
    policy_cfg = (PolicyConfig(kind=policy) if isinstance(policy, str) else policy).resolved()
    cfg = config or CloneConfig()
    check_dataset(dataset, arena)
    if len(dataset.test_episodes) == 0 or len(dataset.train_episodes) == 0:
        raise OpforError(
            f"{dataset.path}: cloning needs train and test episodes; this dataset has "
            f"{len(dataset.train_episodes)} train and {len(dataset.test_episodes)} test episodes",
            hint="record it with a --test-fraction above 0 and at least two episodes",
        )
    out = Path(out)
    identity = _identity(policy_cfg, cfg, dataset)
    checkpoint = _open_out(out, identity, resume)

    torch.manual_seed(cfg.seed)
    net = build_policy(policy_cfg, dataset.observation_space, dataset.action_space, cfg.lr)
    if init is not None:
        net.load_state_dict(init.state_dict())
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, eps=1e-5, fused=True)
    source = WindowSource(dataset, policy_cfg.frames, cfg.gamma)
    train_episodes = dataset.train_episodes if repeats is None else np.repeat(dataset.train_episodes, repeats)
    train_rows = source.rows(train_episodes)
    if extra_rows is not None and len(extra_rows):
        train_rows = np.concatenate([train_rows, np.asarray(extra_rows, np.int64)])
    test_rows = source.rows(dataset.test_episodes)
    sequence = policy_cfg.kind == "gpt2"
    per_epoch = _batches_per_epoch(source, train_rows, sequence, cfg)
    total, warmup = per_epoch * cfg.epochs, max(1, round(cfg.warmup * per_epoch * cfg.epochs))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: _lr_factor(s, total, warmup))
    sample_rng = np.random.default_rng([cfg.seed, 0x7E57])
    epoch_test_rows = test_rows
    if 0 < cfg.eval_steps < len(test_rows):
        epoch_test_rows = _episode_sample(dataset, dataset.test_episodes, cfg.eval_steps, sample_rng)
    train_sample = _episode_sample(dataset, dataset.train_episodes, len(test_rows), sample_rng)
    history: list[dict[str, Any]] = []
    start_epoch, seconds = 0, 0.0
    if checkpoint is not None:
        net.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        scheduler.load_state_dict(checkpoint["scheduler"])
        history, start_epoch, seconds = checkpoint["history"], checkpoint["epoch"], checkpoint["seconds"]

    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(out / "tb"))
    bar = _Progress(progress)
    try:
        for epoch in range(start_epoch, cfg.epochs):
            t0 = time.perf_counter()
            rng = np.random.default_rng([cfg.seed, epoch])
            stats = train_epoch(
                net,
                optimizer,
                scheduler,
                epoch_batches(source, train_rows, sequence, cfg.batch_size, rng, cfg.sequence_steps),
                cfg.value_coef,
                on_batch=bar.batch_hook(f"epoch {epoch + 1}/{cfg.epochs}", per_epoch),
                writer=writer,
                global_step=epoch * per_epoch,
                rule_mass=rule_mass,
                void=void,
            )
            train_seconds = time.perf_counter() - t0
            predicted = predict_actions(net, source, epoch_test_rows, cfg.eval_batch_size)
            test_acc = float((predicted == source.actions[epoch_test_rows]).mean())
            seconds += time.perf_counter() - t0
            row = {
                "epoch": epoch + 1,
                **stats,
                "test_accuracy": test_acc,
                "train_seconds": train_seconds,
                "seconds": time.perf_counter() - t0,
            }
            history.append(row)
            writer.add_scalar("test/accuracy", test_acc, epoch + 1)
            writer.add_scalar("train/epoch_accuracy", stats["train_accuracy"], epoch + 1)
            writer.flush()
            bar.epoch_done(row)
            _save_checkpoint(
                out,
                {
                    "identity": identity,
                    "epoch": epoch + 1,
                    "seconds": seconds,
                    "history": history,
                    "model": net.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict(),
                },
            )
            if on_epoch is not None:
                on_epoch(row)
    finally:
        bar.close()
        writer.close()

    names = (dataset.label_names, dataset.action_names)
    # A behavior that never reloads twice in a row makes the second reload void for its clones.
    again = reloads_after_reload(dataset)
    test = accuracy_report(net, source, test_rows, cfg.eval_batch_size, *names)
    train = accuracy_report(net, source, train_sample, cfg.eval_batch_size, *names)
    metrics = {
        "policy": policy_cfg.kind,
        "test_accuracy": test["accuracy"],
        "train_accuracy": train["accuracy"],
        "epochs": cfg.epochs,
        "samples": int(len(train_rows) * cfg.epochs),
        "seconds": seconds,
        "seconds_per_epoch": float(np.mean([h["train_seconds"] for h in history])),
        "dataset_sha256": dataset.sha256,
        "dataset": str(dataset.path),
        "frames": policy_cfg.frames,
        "parameters": int(sum(p.numel() for p in net.parameters())),
        "train_steps": len(train_rows),
        "test_steps": len(test_rows),
        "test_episodes": len(dataset.test_episodes),
        "test_accuracy_by_label": test["by_label"],
        "test_accuracy_by_action": test["by_action"],
        "history": history,
        "behavior_reloads_after_reload": again,
    }
    run = save_run(
        out,
        net,
        dataset.arena,
        config=identity,
        metrics=metrics,
        provenance={
            "made_by": "opfor clone",
            "dataset": {
                "path": str(dataset.path),
                "sha256": dataset.sha256,
                "behavior": dataset.meta.get("behavior"),
                "recording": dataset.meta.get("recording"),
            },
            "seed": cfg.seed,
        },
        void_repeated_reload=again == 0,
    )
    (out / CHECKPOINT).unlink(missing_ok=True)
    return run


def _batches_per_epoch(source: WindowSource, train_rows: np.ndarray, sequence: bool, cfg: CloneConfig) -> int:
    if not sequence:
        return math.ceil(len(train_rows) / cfg.batch_size)
    # Runs per epoch: about steps / sequence_steps, plus one per episode for its tail.
    k = cfg.sequence_steps
    first = source.first[train_rows]
    episodes = int(np.sum(np.r_[True, (first[1:] != first[:-1]) | (np.diff(train_rows) != 1)]))
    return math.ceil((len(train_rows) / k + episodes) / max(1, cfg.batch_size // k))


def _episode_sample(
    dataset: Dataset, episodes: np.ndarray, steps: int, rng: np.random.Generator
) -> np.ndarray:
    """The sorted rows of a seeded sample of ``episodes`` holding at least ``steps`` steps (or all)."""
    order = rng.permutation(episodes)
    lengths = np.array([dataset.episodes[k].length for k in order])
    count = int(np.searchsorted(np.cumsum(lengths), steps) + 1)
    return np.sort(dataset.episode_rows(np.sort(order[:count])))


def train_epoch(
    policy: OpforPolicy,
    optimizer: torch.optim.Optimizer,
    scheduler,
    batches,
    value_coef: float,
    *,
    on_batch: Callable[[int, float, float], None] | None = None,
    writer=None,
    global_step: int = 0,
    rule_mass: tuple[np.ndarray, float] | None = None,
    void: tuple[np.ndarray, int] | None = None,
) -> dict[str, float]:
    """One pass of gradient steps over ``batches``; mean losses and running accuracy of the epoch."""
    policy.set_training_mode(True)
    n = correct = 0
    ce_sum = vf_sum = 0.0
    step = global_step
    for batch in batches:
        loss, ce, vf, hits = batch_loss(policy, batch, value_coef, rule_mass, void)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        k = batch.samples
        n += k
        correct += int(hits)
        ce_sum += ce.item() * k
        vf_sum += vf.item() * k
        step += 1
        if writer is not None and step % 50 == 0:
            writer.add_scalar("train/loss", ce.item(), step)
            writer.add_scalar("train/value_loss", vf.item(), step)
            writer.add_scalar("train/lr", scheduler.get_last_lr()[0], step)
        if on_batch is not None:
            on_batch(k, ce.item(), int(hits) / max(1, k))
    policy.set_training_mode(False)
    return {
        "train_loss": ce_sum / max(1, n),
        "value_loss": vf_sum / max(1, n),
        "train_accuracy": correct / max(1, n),
        "samples": n,
    }


def _open_out(out: Path, identity: dict[str, Any], resume: bool) -> dict[str, Any] | None:
    """Check the run dir may be written; the checkpoint to resume from, if any."""
    if (out / "run.json").exists():
        raise OpforError(
            f"{out}: already holds a finished run", hint="choose another --out, or delete the directory"
        )
    ckpt = out / CHECKPOINT
    if ckpt.exists() and not resume:
        raise OpforError(
            f"{out}: holds an unfinished clone", hint="add --resume to continue it, or choose another --out"
        )
    # "dagger": a DAgger clone's intermediate fits (opfor.dagger), the last fit being this run.
    if out.exists() and not ckpt.exists() and any(p.name not in ("tb", "dagger") for p in out.iterdir()):
        raise OpforError(f"{out}: exists and is not a run directory", hint="choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    if not ckpt.exists():
        return None
    try:
        state = torch.load(ckpt, weights_only=True)
    except Exception as exc:
        raise OpforError(f"{ckpt}: cannot read the checkpoint: {exc}") from None
    if state.get("identity") != identity:
        raise OpforError(
            f"{ckpt}: the unfinished clone used other settings or another dataset",
            hint="resume with the same dataset and options, or choose another --out",
        )
    return state


def _save_checkpoint(out: Path, state: dict[str, Any]) -> None:
    tmp = out / (CHECKPOINT + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, out / CHECKPOINT)


class _Progress:
    """A rich progress bar over an epoch's batches, and one printed line per finished epoch."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.progress = None
        if enabled:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self.progress = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("loss {task.fields[loss]:.4f}  acc {task.fields[acc]:.2%}"),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
            )
            self.progress.start()
        self.task = None

    def batch_hook(self, description: str, total: int) -> Callable[[int, float, float], None] | None:
        """The per-batch callback for one epoch (None when disabled)."""
        if self.progress is None:
            return None
        if self.task is not None:
            self.progress.remove_task(self.task)
        self.task = self.progress.add_task(description, total=total, loss=0.0, acc=0.0)
        ema = {"loss": None, "acc": None}

        def hook(samples: int, loss: float, acc: float) -> None:
            for key, v in (("loss", loss), ("acc", acc)):
                ema[key] = v if ema[key] is None else 0.98 * ema[key] + 0.02 * v
            self.progress.update(self.task, advance=1, loss=ema["loss"], acc=ema["acc"])

        return hook

    def epoch_done(self, row: dict[str, Any]) -> None:
        """Close the epoch's bar (the batch count was estimated) and print its line above it."""
        if self.progress is None:
            return
        if self.task is not None:
            done = next(t.completed for t in self.progress.tasks if t.id == self.task)
            self.progress.update(self.task, total=done)
        self.progress.console.print(
            f"epoch {row['epoch']:>3}  loss {row['train_loss']:.4f}  value {row['value_loss']:.2f}  "
            f"train {row['train_accuracy']:.2%}  test {row['test_accuracy']:.2%}  {row['seconds']:.0f} s"
        )

    def close(self) -> None:
        """Stop the bar."""
        if self.progress is not None:
            self.progress.stop()

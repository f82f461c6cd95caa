"""The training loop: the paper's recipe, a time-block split, the best epoch kept.

Defaults are the paper's: 80/20 split, 10 epochs of 20,000 augmented samples,
Adam at 1e-4, mean squared error. Each epoch's model is scored on the untouched
validation frames; the one with the lowest validation MSE is what gets exported.
One seed fixes the split, the weights' initialisation and every augmentation,
so the same data, seed and machine give the same model.

With `outputs=2` the model learns the recorded throttle too: the loss is the steering
MSE plus `throttle_weight` times the throttle MSE, and the best epoch is the one with
the lowest such loss on the validation frames.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from rolle.pipeline.runreader import steering_histogram
from rolle.train.augment import Augment
from rolle.train.data import HIST_BINS, Dataset, balance_weights, batches
from rolle.train.model import PilotNet
from rolle.train.split import time_block_split

VAL_BATCH = 256
# Channels-last runs oneDNN's convolutions about 20% faster on CPU; the weights
# (and so the exported model) are the same numbers either way.
LAYOUT = torch.channels_last


def _input(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(x).contiguous(memory_format=LAYOUT)


@dataclass(frozen=True)
class Settings:
    epochs: int = 10
    samples_per_epoch: int = 20_000
    lr: float = 1e-4
    batch: int = 64
    val_split: float = 0.2
    seed: int = 0
    balance: bool = False
    augment: Augment = field(default_factory=Augment)
    outputs: int = 1  # 1: steering; 2: steering and throttle
    # The throttle's weight in the loss against the steering's 1. Half by default: a
    # steering error puts the car off the road, a throttle error costs time (and the car
    # caps and rate-limits the model's throttle in any case), so steering keeps most of
    # the network's attention. Not tuned by a measurement yet.
    throttle_weight: float = 0.5


@dataclass
class Result:
    model: PilotNet  # the best validation epoch's weights, in eval mode
    train_mse: list[float]
    val_mse: list[float]  # the steering's
    epoch_seconds: list[float]
    best_epoch: int
    train_idx: np.ndarray
    val_idx: np.ndarray
    hist_before: dict
    hist_after: dict
    seconds: float
    samples_seen: int
    val_throttle_mse: list[float] = field(default_factory=list)  # outputs=2 only


def weighted_mse(pred: torch.Tensor, y: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """The training loss: squared errors weighted per sample (takeover frames count more).

    Normalised by the weights' sum, so with every weight 1 it is exactly the paper's MSE.
    """
    return torch.sum(w * (pred - y) ** 2) / torch.sum(w)


def val_mse(
    model: PilotNet, data: Dataset, idx: np.ndarray, device: torch.device | str = "cpu"
) -> float:
    """The steering's MSE on the frames `idx`."""
    return val_errors(model, data, idx, device)[0]


def val_errors(
    model: PilotNet, data: Dataset, idx: np.ndarray, device: torch.device | str = "cpu"
) -> tuple[float, float | None]:
    """(steering MSE, throttle MSE or None for a steering-only model) on the frames `idx`."""
    model.eval()
    two = getattr(model, "outputs", 1) == 2
    steer = thr = 0.0
    with torch.no_grad():
        for start in range(0, len(idx), VAL_BATCH):
            part = idx[start : start + VAL_BATCH]
            x = _input(data.images[part].astype(np.float32)).to(device)
            y = torch.from_numpy(data.steering[part]).to(device)
            out = model(x)
            steer += float(((out[:, 0] - y) ** 2).sum())
            if two:
                t = torch.from_numpy(data.throttle[part]).to(device)
                thr += float(((out[:, 1] - t) ** 2).sum())
    return steer / len(idx), (thr / len(idx) if two else None)


def train(
    data: Dataset,
    settings: Settings,
    on_batch: Callable[[int, int, float], None] | None = None,
    on_epoch: Callable[[int, float, float, float], None] | None = None,
    device: torch.device | str = "cpu",
    init: dict | None = None,
) -> Result:
    """Train PilotNet on a dataset. on_batch(epoch, samples_done, running_mse); on_epoch(epoch, train, val, s).

    `init`: a PilotNet state dict to start from (a warm start) instead of fresh weights."""
    started = time.monotonic()
    train_idx, val_idx = time_block_split(
        data.run, data.timestamps, settings.val_split, settings.seed
    )
    rng = np.random.default_rng(settings.seed)
    torch.manual_seed(settings.seed)
    two = settings.outputs == 2
    model = PilotNet(settings.outputs)
    if init is not None:
        model.load_state_dict(init)
    model = model.to(device, memory_format=LAYOUT)
    opt = torch.optim.Adam(model.parameters(), lr=settings.lr)
    weights = balance_weights(data.steering[train_idx]) if settings.balance else None

    after_counts = np.zeros(HIST_BINS, np.int64)
    edges = np.linspace(-1.0, 1.0, HIST_BINS + 1)
    history_train, history_val, history_thr, seconds = [], [], [], []
    best_val, best_state, best_epoch = math.inf, None, 0
    for epoch in range(1, settings.epochs + 1):
        t0 = time.monotonic()
        model.train()
        loss_sum, seen = 0.0, 0
        for x, y, w, t in batches(
            data,
            train_idx,
            settings.batch,
            settings.samples_per_epoch,
            rng,
            settings.augment,
            weights,
            loss_weights=True,
            throttle=True,
        ):
            after_counts += np.histogram(y, bins=edges)[0]
            opt.zero_grad(set_to_none=True)
            out = model(_input(x).to(device))
            pred = out[:, 0]
            target = torch.from_numpy(y).to(device)
            w = torch.from_numpy(w).to(device)
            loss = weighted_mse(pred, target, w)
            if two:  # takeover frames weigh as much in the throttle as in the steering
                thr_target = torch.from_numpy(t).to(device)
                loss = loss + settings.throttle_weight * weighted_mse(out[:, 1], thr_target, w)
            loss.backward()
            opt.step()
            # The reported training MSE stays the plain one, comparable with validation.
            loss_sum += float(torch.sum((pred.detach() - target) ** 2))
            seen += len(y)
            if on_batch:
                on_batch(epoch, seen, loss_sum / seen)
        train_mse = loss_sum / seen
        v, v_thr = val_errors(model, data, val_idx, device)
        history_train.append(train_mse)
        history_val.append(v)
        if v_thr is not None:
            history_thr.append(v_thr)
        seconds.append(time.monotonic() - t0)
        score = v if v_thr is None else v + settings.throttle_weight * v_thr
        if score < best_val:
            best_val, best_epoch = score, epoch
            best_state = copy.deepcopy(model.state_dict())
        if on_epoch:
            on_epoch(epoch, train_mse, v, seconds[-1])
    if best_state is None:  # every epoch's validation was NaN: keep the last weights
        best_epoch, best_state = settings.epochs, model.state_dict()
    model = PilotNet(settings.outputs)  # on the CPU in the default layout, ready for export
    model.load_state_dict(best_state)
    model.eval()
    hist_after = {
        "edges": [round(float(e), 4) for e in edges],
        "counts": [int(c) for c in after_counts],
    }
    return Result(
        model=model,
        train_mse=history_train,
        val_mse=history_val,
        epoch_seconds=seconds,
        best_epoch=best_epoch,
        train_idx=train_idx,
        val_idx=val_idx,
        hist_before=steering_histogram(data.steering[train_idx], bins=HIST_BINS),
        hist_after=hist_after,
        seconds=time.monotonic() - started,
        samples_seen=settings.epochs * settings.samples_per_epoch,
        val_throttle_mse=history_thr,
    )

"""Training the TCN: stratified split, augmentation, AdamW, early stopping on validation macro-F1.

Deterministic on CPU for a given seed, thread count and machine: torch and numpy RNGs are seeded
from `numpy.random.SeedSequence(seed)`, deterministic algorithms are on, batches are drawn in a
fixed order. Another thread count (or CPU) sums in another order: a different but equivalent
model, whose weights drift further apart with the epochs (not a rounding-level difference).
Real series are split into train/validation by class; synthetic (twin) series only ever
join the training side, so the validation figures are on real recordings the model never saw.
"""

import dataclasses as dc
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

from perception.data import Dataset, channel_stats
from perception.evaluate import confusion_matrix, macro_f1
from perception.tcn import Tcn, TcnConfig

# Upper bound of `TrainConfig.epochs` and `.patience`.
MAX_EPOCHS = 1_000_000


@dc.dataclass
class TrainConfig:
    seed: int = 0
    epochs: int = 300
    batch_size: int = 32
    lr: float = 3e-3
    weight_decay: float = 1e-2
    # Stop after this many epochs without a better validation macro-F1 (ties: lower loss).
    patience: int = 100
    val_fraction: float = 0.2
    # Augmentation of training series (counts are raw sensor units). Off by default: on the
    # published data it did not beat plain training (gain jitter hurt: the force magnitude
    # separates R2 from R3). Kept for twin data and experiments.
    gain_jitter: float = 0.0  # per-series per-channel gain factor 1 +- U(gain_jitter)
    offset_jitter: float = 0.0  # per-series per-channel additive offset +- U(counts)
    noise_std: float = 0.0  # white noise (counts)
    # The recording started up to +- this many samples later/earlier: the window [s, s + T) of
    # the whole series (`Dataset.tail` holds its samples past T; past its end the last sample is
    # held, as the length policy pads) or, for s < 0, its zeroed first sample held longer.
    max_shift: int = 0
    label_smoothing: float = 0.0
    # >0: mixup (Zhang et al. 2018) with a Beta(mixup, mixup) weight per batch: each series is
    # blended with another of the batch and the loss with both labels; 0 = off.
    mixup: float = 0.0
    # >0: validation and the saved model use an exponential moving average of the weights
    # (per optimiser step); 0 = the raw weights.
    ema_decay: float = 0.0
    # Learn one row-stochastic label-transition matrix T_s per recording session
    # (`perception.sessions`): the TCN's classes stay on one physical scale (the session with the
    # most training series, T = identity), each other session maps them to its own labels.
    session_transitions: bool = False
    # "best": keep the epoch with the best validation macro-F1 (early stopping, optimistic for
    # the validation figure); "last": train all epochs and keep the final weights, so the
    # validation split only measures (it chooses no epoch; the CV, which holds out the
    # validation series too, is the figure to compare settings by).
    select: str = "best"

    def validate(self, length: int | None = None):
        """Raise ValueError naming the first bad option; `length`: the series length T the
        options will be used with (a time shift must leave part of the series)."""
        def bad(field, why):
            raise ValueError(f"training option {field} = {getattr(self, field)!r}: {why}")

        for f in ("seed", "epochs", "batch_size", "patience", "max_shift"):
            v = getattr(self, f)
            # (numpy integers are ints too; a bool is not a count)
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
                bad(f, "must be a whole number (int)")
        for f in ("lr", "weight_decay", "val_fraction", "gain_jitter", "offset_jitter",
                  "noise_std", "label_smoothing", "mixup", "ema_decay"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                bad(f, "must be a finite number")
        if not isinstance(self.session_transitions, (bool, np.bool_)):
            bad("session_transitions", "must be true or false")
        if self.seed < 0:
            bad("seed", "must be >= 0")
        if self.epochs < 1:
            bad("epochs", "must be >= 1")
        # Far beyond any training run (days of epochs on the published data); a count past
        # sys.maxsize overflowed the epoch range's len() (tqdm) in a traceback.
        for f in ("epochs", "patience"):
            if getattr(self, f) > MAX_EPOCHS:
                bad(f, f"must be <= {MAX_EPOCHS:_}")
        if self.batch_size < 1:
            bad("batch_size", "must be >= 1")
        if not self.lr > 0:
            bad("lr", "must be > 0")
        # The weights are float32: a step or decay beyond its range is no learning rate.
        for f in ("lr", "weight_decay"):
            if getattr(self, f) > 1e6:
                bad(f, "must be <= 1e6 (the weights are float32)")
        if self.weight_decay < 0:
            bad("weight_decay", "must be >= 0")
        if self.patience < 1:
            bad("patience", "must be >= 1")
        if not 0.0 < self.val_fraction < 1.0:
            bad("val_fraction", "must lie in (0, 1)")
        for f in ("gain_jitter", "offset_jitter", "noise_std", "label_smoothing", "mixup"):
            if getattr(self, f) < 0:
                bad(f, "must be >= 0")
        if self.max_shift < 0:
            bad("max_shift", "must be >= 0")
        if length is not None and self.max_shift >= length:
            bad("max_shift", f"must be below the series length T = {length} (perception.length)")
        if not 0.0 <= self.ema_decay < 1.0:
            bad("ema_decay", "must lie in [0, 1)")
        if self.label_smoothing >= 1.0:
            bad("label_smoothing", "must be < 1 (1 would erase the labels)")
        if self.session_transitions and (self.mixup > 0 or self.label_smoothing > 0):
            bad("session_transitions", "cannot be combined with mixup or label smoothing "
                "(the transition layer is trained by the plain likelihood of the labels)")
        if self.select not in ("best", "last"):
            bad("select", 'must be "best" or "last"')


class TrainingDiverged(ValueError):
    """The loss became NaN/inf: the weights are not a model (nothing is saved)."""


@dc.dataclass
class EpochRecord:
    epoch: int
    train_loss: float
    train_accuracy: float
    val_loss: float
    val_accuracy: float
    val_macro_f1: float
    seconds: float


@dc.dataclass
class TrainResult:
    # One Tcn, or a list of Tcns for an ensemble (`train_ensemble`).
    model: Tcn | list
    # An ensemble of K > 1 has no curve of its own (empty: its members' are in `members`), and
    # a kept epoch only when every member kept the same one after running as many (else None).
    history: list[EpochRecord]
    best_epoch: int | None
    val_confusion: np.ndarray
    seconds: float
    # Ensemble: one TrainResult per member (their own curves and validation figures).
    members: list = dc.field(default_factory=list)

    @property
    def models(self) -> list:
        return list(self.model) if isinstance(self.model, (list, tuple)) else [self.model]


def seed_everything(seed: int):
    ss = np.random.SeedSequence(seed)
    torch_seed, np_seed = ss.spawn(2)
    torch.manual_seed(int(torch_seed.generate_state(1, dtype=np.uint64)[0] % (2**63)))
    torch.use_deterministic_algorithms(True)
    return np.random.default_rng(np_seed)


def augment(batch: np.ndarray, cfg: TrainConfig, rng: np.random.Generator,
            tail: np.ndarray | None = None) -> np.ndarray:
    """Gain/offset jitter, a time shift and noise on (B, T, C) raw-count series; `tail`
    (B, K, C): each series' samples after its first T (`Dataset.tail`), which a later start
    brings into the window."""
    b, t, c = batch.shape
    out = batch.astype(np.float32, copy=True)
    if cfg.max_shift > 0:
        shifts = rng.integers(-cfg.max_shift, cfg.max_shift + 1, size=b)
        for i, s in enumerate(shifts):
            if s > 0:  # recording started later: the window moves s samples on
                ahead = batch[i, s:] if tail is None else np.concatenate([batch[i, s:],
                                                                          tail[i, :s]])
                held = t - len(ahead)  # past the kept samples: hold the last (length policy)
                out[i] = np.concatenate([ahead, np.repeat(ahead[-1:], held, 0)]) if held \
                    else ahead
            elif s < 0:  # started earlier: hold the first sample (the zeroed start) longer
                out[i] = np.concatenate([np.repeat(batch[i, :1], -s, 0), batch[i, :t + s]])
    if cfg.gain_jitter > 0:
        out *= (1.0 + rng.uniform(-cfg.gain_jitter, cfg.gain_jitter, size=(b, 1, c))).astype(
            np.float32)
    if cfg.offset_jitter > 0:
        out += rng.uniform(-cfg.offset_jitter, cfg.offset_jitter, size=(b, 1, c)).astype(
            np.float32)
    if cfg.noise_std > 0:
        out += rng.normal(0.0, cfg.noise_std, size=out.shape).astype(np.float32)
    return out


def _evaluate(model: Tcn, x: torch.Tensor, y: torch.Tensor, n_classes: int, layer=None,
              sessions=None):
    model.eval()
    with torch.no_grad():
        logits = model(x)
        if not torch.isfinite(logits).all():
            # finite weights can still overflow (a last optimiser step too large): not a model
            return math.nan, math.nan, math.nan, None
        if layer is not None:
            log_q = layer.log_probs(logits, layer.index(sessions))
            loss = nn.functional.nll_loss(log_q, y).item()
            pred = log_q.argmax(1).numpy()
        else:
            loss = nn.functional.cross_entropy(logits, y).item()
            pred = logits.argmax(1).numpy()
    conf = confusion_matrix(y.numpy(), pred, n_classes)
    return loss, float((pred == y.numpy()).mean()), macro_f1(conf), conf


def train(train_set: Dataset, valid_set: Dataset, tcn_config: TcnConfig | None = None,
          cfg: TrainConfig | None = None,
          on_epoch: Callable[[EpochRecord], None] | None = None,
          epoch_iter: Callable = None) -> TrainResult:
    """Train a Tcn on `train_set`, select the epoch with the best validation macro-F1.

    `tcn_config.length` must equal the series length. With `tcn_config.normalize` the channel
    statistics are taken from `train_set` and stored in the config. `epoch_iter(range)` may wrap
    the epoch loop (a progress bar). Seeded by `cfg.seed` alone, under torch's deterministic
    algorithms; the caller's torch CPU RNG state and deterministic setting are restored after
    (training runs on the CPU).
    """
    # (a notebook's own torch seed, and its non-deterministic ops, must survive a training)
    deterministic = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    with torch.random.fork_rng(devices=[]):
        try:
            return _train(train_set, valid_set, tcn_config, cfg, on_epoch, epoch_iter)
        finally:
            torch.use_deterministic_algorithms(deterministic, warn_only=warn_only)


def _train(train_set, valid_set, tcn_config, cfg, on_epoch, epoch_iter) -> TrainResult:
    cfg = cfg or TrainConfig()
    cfg.validate(length=train_set.length)
    tcn_config = tcn_config or TcnConfig(length=train_set.length)
    if train_set.labels is None or valid_set.labels is None:
        raise ValueError("training needs labelled train and validation sets")
    if train_set.length != tcn_config.length or valid_set.length != tcn_config.length:
        raise ValueError(f"series length {train_set.length}/{valid_set.length} differs from "
                         f"TcnConfig.length {tcn_config.length}")
    if len(valid_set) == 0 or len(train_set) == 0:
        raise ValueError("empty train or validation set")
    n = tcn_config.n
    if tcn_config.normalize:
        mean, std = channel_stats(train_set.series)
        tcn_config = dc.replace(tcn_config, channel_mean=[float(v) for v in mean],
                                channel_std=[float(v) for v in std])
    rng = seed_everything(cfg.seed)
    model = Tcn(tcn_config)
    params = list(model.parameters())
    layer = train_sessions = valid_sessions = None
    if cfg.session_transitions:
        from perception.sessions import SessionTransitions

        train_sessions = train_set.sessions()
        valid_sessions = valid_set.sessions()
        layer = SessionTransitions(train_sessions, tcn_config.n_classes)
        params.append(layer.logits)
        s_train = layer.index(train_sessions).numpy()
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs,
                                                       eta_min=cfg.lr * 0.02)
    loss_fn = nn.CrossEntropyLoss(label_smoothing=cfg.label_smoothing)
    ema = None
    if cfg.ema_decay > 0:
        ema = torch.optim.swa_utils.AveragedModel(
            model, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(cfg.ema_decay),
            use_buffers=True)
    x_train = train_set.series
    tail_train = train_set.tail
    y_train = train_set.labels + n
    x_val = torch.from_numpy(valid_set.series)
    y_val = torch.from_numpy(valid_set.labels + n)
    history: list[EpochRecord] = []
    best = None  # ((f1, -loss), epoch, state, conf, session transitions or None)
    since_best = 0
    t0 = time.perf_counter()
    epochs = range(1, cfg.epochs + 1)
    for epoch in (epoch_iter(epochs) if epoch_iter else epochs):
        te = time.perf_counter()
        model.train()
        order = rng.permutation(len(x_train))
        total, correct, loss_sum = 0, 0, 0.0
        for start in range(0, len(order), cfg.batch_size):
            idx = order[start:start + cfg.batch_size]
            xb = torch.from_numpy(augment(x_train[idx], cfg, rng, tail_train[idx]))
            yb = torch.from_numpy(y_train[idx])
            opt.zero_grad()
            if layer is not None:
                logits = model(xb)
                loss = nn.functional.nll_loss(
                    layer.log_probs(logits, torch.from_numpy(s_train[idx])), yb)
            elif cfg.mixup > 0:
                lam = float(rng.beta(cfg.mixup, cfg.mixup))
                perm = torch.from_numpy(rng.permutation(len(idx)))
                logits = model(lam * xb + (1.0 - lam) * xb[perm])
                loss = lam * loss_fn(logits, yb) + (1.0 - lam) * loss_fn(logits, yb[perm])
            else:
                logits = model(xb)
                loss = loss_fn(logits, yb)
            loss.backward()
            opt.step()
            if ema is not None:
                ema.update_parameters(model)
            loss_sum += loss.item() * len(idx)
            correct += int((logits.argmax(1) == yb).sum())
            total += len(idx)
        sched.step()
        if not math.isfinite(loss_sum):
            raise TrainingDiverged(f"training diverged at epoch {epoch}: the training loss is "
                                   f"{loss_sum / total} (lower --lr, check the data); nothing "
                                   "was saved")
        scored = model if ema is None else ema.module
        val_loss, val_acc, val_f1, conf = _evaluate(scored, x_val, y_val, tcn_config.n_classes,
                                                    layer, valid_sessions)
        if conf is None or (len(x_val) and not math.isfinite(val_loss)):
            raise TrainingDiverged(f"training diverged at epoch {epoch}: the network's output on "
                                   "the validation series is not finite (lower --lr, check the "
                                   "data); nothing was saved")
        rec = EpochRecord(epoch, loss_sum / total, correct / total, val_loss, val_acc, val_f1,
                          time.perf_counter() - te)
        history.append(rec)
        if on_epoch:
            on_epoch(rec)
        key = (val_f1, -val_loss)
        if cfg.select == "last":
            if epoch == cfg.epochs:
                state = {k: v.detach().clone() for k, v in scored.state_dict().items()}
                best = (key, epoch, state, conf, layer and layer.to_dict())
        elif best is None or key > best[0]:
            state = {k: v.detach().clone() for k, v in scored.state_dict().items()}
            best = (key, epoch, state, conf, layer and layer.to_dict())
            since_best = 0
        else:
            since_best += 1
            if since_best >= cfg.patience and cfg.select == "best":
                break
    _, best_epoch, state, conf, transitions = best
    model.load_state_dict(state)
    model.eval()
    with torch.no_grad():
        # in chunks: a generated training set (700k series) would not fit one forward pass
        if not all(torch.isfinite(model(torch.from_numpy(x_train[i:i + 4096]))).all()
                   for i in range(0, len(x_train), 4096)):
            raise TrainingDiverged(f"training diverged by epoch {best_epoch}: the kept weights "
                                   "give a non-finite output on training series (lower --lr); "
                                   "nothing was saved")
    if transitions is not None:  # the layer of the kept epoch, carried with the TCN
        model.session_transitions = transitions
    return TrainResult(model=model, history=history, best_epoch=best_epoch, val_confusion=conf,
                       seconds=time.perf_counter() - t0)


def train_ensemble(train_set: Dataset, valid_set: Dataset, tcn_config: TcnConfig | None = None,
                   cfg: TrainConfig | None = None, members: int = 1,
                   on_member: Callable | None = None, on_epoch: Callable | None = None,
                   epoch_iter: Callable = None) -> TrainResult:
    """Train `members` TCNs on the same training series (seeds `perception.cv.member_seed`
    of `cfg.seed`); the validation confusion is that of the ensemble (mean of the members'
    softmax probabilities). `members=1` is one TCN trained with the member-0 seed."""
    from perception.cv import train_members

    cfg = cfg or TrainConfig()
    t0 = time.perf_counter()
    results = train_members(train_set, valid_set, tcn_config or TcnConfig(length=train_set.length),
                            cfg, members, on_member=on_member, on_epoch=on_epoch,
                            epoch_iter=epoch_iter)
    return ensemble_result(results, valid_set, seconds=time.perf_counter() - t0)


def ensemble_result(results, valid_set: Dataset, seconds: float | None = None) -> TrainResult:
    """One TrainResult for trained members: the validation confusion of their mean
    probabilities (each series in its own session's labels), `seconds` (default: the members'
    training times summed)."""
    from perception.cv import member_probs

    models = [r.model for r in results]
    n = models[0].config.n
    probs = member_probs(models, valid_set.series, valid_set.sessions()).mean(0)
    conf = confusion_matrix(valid_set.labels + n, probs.argmax(1), models[0].config.n_classes)
    if len(results) == 1:
        history, best_epoch = results[0].history, results[0].best_epoch
    else:
        # (member 0's epoch said nothing of the others: with --select best each stops on its own)
        history = []
        same = len({(r.best_epoch, len(r.history)) for r in results}) == 1
        best_epoch = results[0].best_epoch if same else None
    return TrainResult(model=models if len(models) > 1 else models[0],
                       history=history, best_epoch=best_epoch,
                       val_confusion=conf,
                       seconds=sum(r.seconds for r in results) if seconds is None else seconds,
                       members=results)


# Slack (mm) on the bounds `offsets_width_bounds` takes from offsets.csv, whose offsets are
# written to 6 decimals.
OFFSETS_ROUNDING_MM = 2e-6


def _offsets_bytes(folder) -> bytes | None:
    """The bytes of `folder`'s offsets.csv, None where there is none; DataError naming it where
    it is no regular file or over `perception.data.MAX_OFFSETS_BYTES`
    (`perception.data.read_regular_file`: a FIFO of that name hung `perception train`, a sparse
    2 GB one was read whole)."""
    from perception.data import MAX_OFFSETS_BYTES, read_regular_file

    path = Path(folder) / "offsets.csv"
    if not os.path.exists(path):
        return None
    return read_regular_file(path, MAX_OFFSETS_BYTES)


def offsets_width_bounds(folder) -> tuple[float, float] | None:
    """(lo, hi): the region widths δ (mm, hi may be inf) a twin dataset's labels are consistent
    with, from its offsets.csv (`ffc-twin dataset generate`: each series' label and the offset
    it was drawn at, uniform within the label's region: M [P_L, P_R], +k [P_R + (k−1)δ,
    P_R + kδ), −k mirrored). The boundary b_k = P_R + kδ lies between the largest offset of
    label k (label 0 for b_0 = P_R) and the smallest of k + 1, so for k < j
    (j − k)·δ ∈ [max_j − min_{k+1}, min_{j+1} − max_k]; the −k side likewise. None: no stamped
    offsets.csv, one that cannot be parsed, or offsets that fit no width (edited by hand).
    DataError naming the file for one that is no regular file or over the cap
    (`_offsets_bytes`)."""
    import csv
    import io

    from perception.data import TWIN_DATASET_STAMP

    raw = _offsets_bytes(folder)  # (outside the try: a DataError is a ValueError)
    if raw is None:
        return None
    labels, offsets = [], []
    try:
        # (utf-8-sig: a BOM an editor wrote before the stamp hid it, and the twin dataset
        # passed as recordings; newline="": as csv wants it)
        f = io.StringIO(raw.decode("utf-8-sig"), newline="")
        if not f.readline().startswith(TWIN_DATASET_STAMP):
            return None
        for row in csv.DictReader(f):
            labels.append(int(row["label"]))
            offsets.append(float(row["offset_mm"]))
    except (UnicodeDecodeError, KeyError, TypeError, ValueError, csv.Error):
        return None
    labels, offsets = np.array(labels), np.array(offsets)
    if not len(labels) or not np.isfinite(offsets).all():
        return None
    lo, hi = 0.0, math.inf
    for sign in (1, -1):
        lab, x = sign * labels, sign * offsets
        n = int(max(lab.max(), 0))
        # b_k within [after[k], before[k]] (±inf where a label is absent)
        after = [x[lab == k].max() if (lab == k).any() else -math.inf for k in range(n + 1)]
        before = [x[lab == k + 1].min() if (lab == k + 1).any() else math.inf
                  for k in range(n + 1)]
        for k in range(n + 1):
            for j in range(k + 1, n + 1):
                lo = max(lo, (after[j] - before[k]) / (j - k))
                hi = min(hi, (before[j] - after[k]) / (j - k))
    lo, hi = lo - OFFSETS_ROUNDING_MM, hi + OFFSETS_ROUNDING_MM
    return (float(max(lo, 0.0)), float(hi)) if lo <= hi else None


def offsets_stamp(folder) -> dict | None:
    """The fields of a twin dataset's offsets.csv stamp line, {name: value text}: `ffc-twin
    dataset generate` writes `# ffc-twin dataset: seed S, engine E, regions.width_mm W,
    sensor.sample_rate F, ffc_twin_version V, drake_version V, torch_version V, numpy_version V`
    (`twin.dataset.stamp_line`; older ones end after the engine, or after regions.width_mm, which
    it writes since 2026-12-24; a UTF-8 BOM before it is read past). None where the folder has
    no such line (no offsets.csv, another first line, not UTF-8); DataError naming the file
    for one that is no regular file or over the cap (`_offsets_bytes`)."""
    from perception.data import TWIN_DATASET_STAMP

    raw = _offsets_bytes(folder)
    if raw is None:
        return None
    try:
        # (the first line, ended by \n, \r\n or \r as a text-mode readline ends it;
        # utf-8-sig: a BOM an editor wrote before the stamp hid it, and the twin dataset passed
        # as recordings)
        line = raw.partition(b"\n")[0].partition(b"\r")[0].decode("utf-8-sig")
    except UnicodeDecodeError:
        return None
    if not line.startswith(TWIN_DATASET_STAMP):
        return None
    fields = {}
    # (each field "name value", split at its first space: a version may read "not installed")
    for part in line[len(TWIN_DATASET_STAMP):].lstrip(":").split(","):
        name, _, value = part.strip().partition(" ")
        if name and value.strip():
            fields.setdefault(name, value.strip())
    return fields


def _stamped_positive(folder, field: str) -> float | None:
    """The positive finite number `field` of `folder`'s offsets.csv stamp line, None where it
    names none (or one that is no such number)."""
    value = (offsets_stamp(folder) or {}).get(field)
    try:
        number = float(value) if value is not None else None
    except ValueError:
        return None
    return number if number is not None and math.isfinite(number) and number > 0 else None


def stamped_label_width(folder) -> float | None:
    """The `regions.width_mm` a twin dataset's offsets.csv names in its stamp line (`ffc-twin
    dataset generate` writes it since 2026-12-24), None where it names none (an older dataset,
    or no offsets.csv)."""
    return _stamped_positive(folder, "regions.width_mm")


def stamped_sample_rate(folder) -> float | None:
    """The `sensor.sample_rate` (Hz) a twin dataset's offsets.csv names in its stamp line (the
    rate its series were sampled at), None where it names none: an older dataset, or a folder of
    recordings (the published format says no rate)."""
    return _stamped_positive(folder, "sensor.sample_rate")


def training_sample_rate(folders) -> tuple[float | None, dict]:
    """(rate, by folder): `stamped_sample_rate` (Hz) of each training folder (str key), and
    their common rate, or None where they differ or one does not say it (recordings)."""
    rates = {str(d): stamped_sample_rate(d) for d in folders}
    values = set(rates.values())
    rate = values.pop() if len(values) == 1 else None
    return rate, rates


def training_stroke_samples(model_dir=None) -> tuple[int, int] | None:
    """(fewest, most) samples of the series the model in `model_dir` was trained on, as its
    training.json's `stroke_samples` records them (`save_training`: the files' lengths before
    the model's T cut or padded them), or None where it records none (no training.json, or one
    written before `perception train` recorded it: the shipped perception/default_model and
    perception/twin_model; `twin.scenario_fit.stroke_fit` then takes the published
    recordings' 58-75). The file is read as UTF-8 with or without a BOM. A training.json that
    is there but cannot be read (no regular file, checked before it is opened: a FIFO would
    block for ever; not UTF-8; no JSON object), and a recorded value that is no such range,
    are a ModelError naming the file: taken as recording none, the model's strokes were
    checked against the published range in silence, and a warning of strokes outside its own
    was lost."""
    import numbers

    from perception.model import ModelError, training_report

    path, doc = training_report(model_dir, "which stroke lengths the model was trained on")
    if doc is None or doc.get("stroke_samples") is None:
        return None
    rng = doc["stroke_samples"]
    ends = [rng.get("min"), rng.get("max")] if isinstance(rng, dict) else [None, None]
    if any(isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1 for v in ends) \
            or ends[0] > ends[1]:
        raise ModelError(f"{path}: stroke_samples = {rng!r}: must be {{\"min\": N, \"max\": "
                         "M}, whole numbers of samples 1 <= N <= M (the training series' "
                         "lengths) or null")
    return int(ends[0]), int(ends[1])


def folder_label_width(folder, scenario_width_mm: float) -> float | None:
    """The region width δ (mm) the labels of training folder `folder` mean: the width its
    offsets.csv's stamp line names (`stamped_label_width`); for an older twin dataset its
    offsets.csv bounds it (`offsets_width_bounds`): `scenario_width_mm` (the training
    scenario's regions.width_mm, most likely the one it was generated with) where it fits,
    else the published δ where that fits, else the shortest decimal within the bounds (None
    where they have no upper end: a one-region-a-side dataset). A folder of another kind (the
    published recordings' format says no width) means the published δ,
    `perception.model.PUBLISHED_WIDTH_MM`."""
    from perception.model import PUBLISHED_WIDTH_MM

    stamped = stamped_label_width(folder)
    if stamped is not None:
        return stamped
    bounds = offsets_width_bounds(folder)
    if bounds is None:
        return PUBLISHED_WIDTH_MM
    lo, hi = bounds
    for width in (scenario_width_mm, PUBLISHED_WIDTH_MM):
        if lo <= width <= hi:
            return float(width)
    if not math.isfinite(hi):
        return None
    mid = 0.5 * (lo + hi)
    return next((round(mid, d) for d in range(1, 7) if lo <= round(mid, d) <= hi), float(mid))


def training_label_width(folders, scenario_width_mm: float) -> tuple[float | None, dict]:
    """(width, by folder): `folder_label_width` of each training folder (str key), and their
    common width, or None where they differ (or one is not known): the model's statuses then
    mean no one mm range (`perception.model.label_width_mm` reads it as NaN)."""
    widths = {str(d): folder_label_width(d, scenario_width_mm) for d in folders}
    values = set(widths.values())
    return (values.pop() if len(values) == 1 else None), widths


def save_training(out, result: TrainResult, *, train_set: Dataset, valid_set: Dataset,
                  train_config: TrainConfig, data, synthetic=(), command: str = "",
                  threads: int = 1, duplicates: int = 0, synthetic_duplicates: int = 0,
                  cv_report: dict | None = None,
                  pseudo: dict | None = None, session_report: dict | None = None,
                  blocks_report: dict | None = None,
                  label_width: tuple[float | None, dict] | None = None,
                  sample_rate: tuple[float | None, dict] | None = None,
                  scenario: dict | None = None, trained_lengths=None) -> dict:
    """Write a trained model folder (weights, config, curve, confusion, split, card).

    `duplicates`: identical series dropped in all, `synthetic_duplicates` of them twin series
    (copies among the twin folders or of a recording). `pseudo`: the self-training summary
    (`perception.pseudo`, as `cmd_train` builds it) when the model is a student trained on
    pseudo-labelled series too. `label_width`: `training_label_width` of the training
    folders (None: the published δ for each), recorded as training.json's `label_width_mm`
    (null where they differ) and `label_widths_mm`. `sample_rate`: `training_sample_rate` of
    the training folders (None: computed here), recorded as `sample_rate_hz` (null where the
    data do not say it or differ) and `sample_rates_hz`; each training folder's offsets.csv
    stamp line (`offsets_stamp`: the seed, engine, width, rate and versions a twin dataset was
    generated with) as `dataset_stamps` {folder: fields}, folders without one (recordings)
    left out. `trained_lengths`: the samples of
    each series the model trained on, before the T cut (default `train_set.lengths`; with
    self-training the pseudo-labelled series' too), recorded as `stroke_samples` {min, max}
    (`training_stroke_samples` reads it back for `twin.scenario_fit.stroke_fit`).
    `scenario`: {file, name, sha256} of the training scenario (`perception.cmd_train`), recorded
    as `scenario`; training.json records `twin.provenance.versions()` too.

    `cv_report`, `session_report`, `blocks_report`: `perception.cv.cross_validate` reports
    (stratified, leave-one-session-out, blocked), recorded as `cv`, `cv_sessions`, `cv_blocks`
    with their out-of-fold predictions in CSV files beside, each with
    `contains_validation_series` (the validation series it held out: all of them, it runs on
    every labelled series) and `synthetic_excluded` (training series it never had: the
    --synthetic ones beside recordings), read from its predictions."""
    import csv
    import json
    import platform

    from perception.evaluate import per_class_accuracy, status_labels, status_names
    from perception.model import save_tcn
    from perception.tcn import count_parameters
    from twin.cli_common import strict_json
    from twin.provenance import utc_now, versions

    out = Path(out)
    models = result.models
    model0 = models[0]
    k = len(models)
    member_results = result.members or [result]
    save_tcn(models if k > 1 else model0, out)
    from perception.model import weights_fingerprint

    # split.json and training.json describe these weights: stamped with their fingerprint, so
    # one copied in from another model folder is refused (evaluate --split, export --from-cv).
    stamp = weights_fingerprint(out)
    with open(out / "training_curve.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["member"] + [fld.name for fld in dc.fields(EpochRecord)])
        for j, mr in enumerate(member_results):
            for rec in mr.history:
                w.writerow([j, rec.epoch] + [f"{getattr(rec, fld.name):.6g}"
                                             for fld in dc.fields(EpochRecord)[1:]])
    n = model0.config.n
    conf = result.val_confusion
    per_class = per_class_accuracy(conf)
    val_f1 = macro_f1(conf)
    member_acc = [float(np.trace(mr.val_confusion) / mr.val_confusion.sum())
                  for mr in member_results]
    member_best = [int(mr.best_epoch) for mr in member_results]
    member_run = [len(mr.history) for mr in member_results]
    # One kept epoch for the whole model only where every member kept it after as many epochs
    # (one TCN, --select last, or a coincidence); otherwise the per-member lists alone.
    whole = {"best_epoch": member_best[0], "epochs_run": member_run[0]} \
        if len(set(zip(member_best, member_run, strict=True))) == 1 else {}
    # (validation_confusion.json is also a counts file `reliability.memory` reads, which refuses
    # keys it does not know: the per-member lists are in training.json)
    (out / "validation_confusion.json").write_text(strict_json({
        "statuses": list(range(-n, n + 1)),
        "confusion": conf.tolist(),
        "per_class_accuracy": [float(v) for v in per_class],
        "accuracy": float(np.trace(conf) / conf.sum()),
        "macro_f1": float(val_f1),
        "member_accuracy": member_acc,
        "n": int(conf.sum()),
        **{key: whole[key] for key in ("best_epoch",) if key in whole},
    }, indent=1) + "\n")  # a class with no validation series: accuracy null

    def side(ds):
        return [{"file": _portable(f), "label": int(lbl), "sha1": h}
                for f, lbl, h in zip(ds.files, ds.labels, ds.hashes, strict=True)]

    (out / "split.json").write_text(json.dumps({
        "note": "series on each side, by content hash (sha1 of the parsed float64 values)",
        "model_sha256": stamp,
        "train": side(train_set), "validation": side(valid_set)}, indent=0) + "\n")
    padded_n = int(train_set.padded.sum() + valid_set.padded.sum())
    repaired_n = int(train_set.repaired.sum() + valid_set.repaired.sum())
    counts_train = train_set.class_counts()
    counts_val = valid_set.class_counts()
    # Statuses the model never saw a series of (it cannot read them; `cmd_train` warns)
    missing = [s for i, s in enumerate(range(-n, n + 1)) if not counts_train[i]]
    # ... and those it trained on that the validation split holds none of (--synthetic beside
    # recordings that lack them, a status of one series): its figure says nothing of them
    unvalidated = [s for i, s in enumerate(range(-n, n + 1))
                   if counts_train[i] and not counts_val[i]]
    if label_width is None:
        from perception.model import PUBLISHED_WIDTH_MM

        label_width = (PUBLISHED_WIDTH_MM,
                       {str(d): PUBLISHED_WIDTH_MM for d in [*data, *synthetic]})
    width_mm, widths_mm = label_width
    if sample_rate is None:
        sample_rate = training_sample_rate([*data, *synthetic])
    rate_hz, rates_hz = sample_rate
    # What made each twin dataset trained on (its `dataset generate` seed and engine among
    # them), as its offsets.csv stamp line says it; recordings have none (left out)
    stamps = {str(d): stamp_fields for d in [*data, *synthetic]
              if (stamp_fields := offsets_stamp(d)) is not None}
    prov = versions()  # (one record: training.json's and the card's)
    lengths = np.asarray(train_set.lengths if trained_lengths is None else trained_lengths)
    stroke = {"min": int(lengths.min()), "max": int(lengths.max())} if len(lengths) else None
    summary = {
        "model_sha256": stamp,
        "command": command,
        "seed": train_config.seed,
        "data": [str(d) for d in data],
        "synthetic": [str(d) for d in synthetic],
        "n_train": len(train_set),
        "n_validation": len(valid_set),
        "duplicates_dropped": duplicates,
        "synthetic_duplicates_dropped": synthetic_duplicates,
        # series shorter than T (padded with their last sample) and NaN/inf samples repaired,
        # over both sides
        "padded": padded_n,
        "repaired_nan": repaired_n,
        # statuses -n..n with no training series
        "missing_statuses": missing,
        # statuses trained on with no validation series
        "unvalidated_statuses": unvalidated,
        **whole,
        # per ensemble member (one entry for a single TCN): the epoch kept, of how many run
        "member_best_epoch": member_best,
        "member_epochs_run": member_run,
        "val_accuracy": float(np.trace(conf) / conf.sum()),
        "val_macro_f1": float(val_f1),
        "members": k,
        "member_val_accuracy": member_acc,
        "val_per_class_accuracy": [float(v) for v in per_class],
        "val_confusion": conf.tolist(),
        "train_seconds": round(result.seconds, 1),
        "threads": threads,
        "parameters": sum(count_parameters(m) for m in models),
        "train_config": dc.asdict(train_config),
        # The region width δ (mm) the labels mean, for the scenarios the model perceives in
        # (`perception.model.label_width_mm`, `twin.scenario_fit.label_width_fit`): null where
        # the training folders' widths differ
        "label_width_mm": width_mm,
        "label_widths_mm": widths_mm,
        # Samples per series of the training side, before the T cut or padding
        # (`training_stroke_samples`; `twin.scenario_fit.stroke_fit` warns of a scenario whose
        # strokes leave it), and the sensor rate they were sampled at where the data say it (a
        # twin dataset's offsets.csv stamp line; recordings do not): null where unknown or the
        # folders differ
        "stroke_samples": stroke,
        "sample_rate_hz": rate_hz,
        "sample_rates_hz": rates_hz,
        # {folder as in data/synthetic: its offsets.csv stamp fields, as text}, twin datasets
        # only (`offsets_stamp`: seed, engine, regions.width_mm, sensor.sample_rate, versions)
        "dataset_stamps": stamps,
        # {file, name, sha256 of the file's text}: the scenario the command loaded (file null:
        # the packaged default.yaml, whose sha256 is given)
        "scenario": scenario,
        **prov,
        "trained_utc": utc_now(),
        "torch": torch.__version__,
        "python": platform.python_version(),
    }
    from perception.cv import format_cv, misread, write_predictions

    # The per-series out-of-fold predictions go to CSV files beside training.json.
    prediction_files = []
    reports = {"cv": cv_report, "cv_sessions": session_report, "cv_blocks": blocks_report}
    for field, csv_name in CV_FIELDS:
        report = reports[field]
        if report is None:
            continue
        summary[field] = {key: v for key, v in report.items()
                          if key not in ("train_config", "predictions")}
        if "predictions" in report:
            # What the CV held out (all its labelled series): the validation series among them
            # (the split is no untouched hold-out where the recipe was chosen by CV figures),
            # and the training series it never had (the saved model trained on them, no CV
            # model did: the --synthetic ones beside recordings).
            held = {row["file"] for row in report["predictions"]}
            summary[field]["contains_validation_series"] = sum(f in held
                                                               for f in valid_set.files)
            summary[field]["synthetic_excluded"] = sum(f not in held for f in train_set.files)
            write_predictions(report, out / csv_name, path_of=_portable)
            summary[field]["predictions_file"] = csv_name
            prediction_files.append(csv_name)
    if pseudo is not None:
        summary["self_training"] = pseudo
    (out / "training.json").write_text(strict_json(summary, indent=1) + "\n")
    names, labels = status_names(n), status_labels(n)
    rows = "\n".join(
        f"| {label} | {counts_train[i]} | {counts_val[i]} | "
        + (f"{int(conf[i, i])}/{int(conf[i].sum())} = {100 * per_class[i]:.2f} % |"
           if conf[i].sum() else "none held out |")
        for i, label in enumerate(labels))
    conf_rows = "\n".join(f"| {names[i]} | " + " | ".join(str(v) for v in conf[i]) + " |"
                          for i in range(2 * n + 1))
    cfg0 = model0.config
    if train_config.select == "last":
        selection = (f"a fixed {train_config.epochs} epochs (cosine schedule), final weights kept: "
                     "the validation split only measured the model, it chose nothing")
    else:
        kept_epochs = ("best epoch " + (f"{member_best[0]} of {member_run[0]} run" if k == 1
                       else "of each member: " + ", ".join(
                           f"{b} of {r} run" for b, r in zip(member_best, member_run,
                                                             strict=True))))
        selection = (f"{kept_epochs} (early stopping on validation macro-F1, patience "
                     f"{train_config.patience})")
    twin_only = not data
    domain = "twin" if twin_only else "real"
    names_of = ", ".join
    data_line = (f"twin series only: {names_of(f'`{d}`' for d in synthetic)}" if twin_only else
                 names_of(f'`{d}`' for d in data)
                 + (" + synthetic " + names_of(f'`{d}`' for d in synthetic) if synthetic else ""))
    synthetic_line = ("Twin-only training: the validation split is twin series too, so it "
                      "measures in-domain perception of the twin's strokes."
                      if twin_only else "Synthetic series, if any, were used for training only.")
    if width_mm is not None:
        width_line = (f"statuses are regions δ = {width_mm:g} mm wide (`label_width_mm`; a "
                      "scenario of another regions.width_mm is warned of)")
    else:
        width_line = ("the training folders' regions are of different widths ("
                      + ", ".join(f"`{d}`: {'unknown' if w is None else f'{w:g} mm'}"
                                  for d, w in widths_mm.items())
                      + "): the statuses mean no one mm range")
    if stroke is None:
        stroke_line = "no training series"
    else:
        stroke_line = (f"the training series hold {stroke['min']}" + (
            f"-{stroke['max']}" if stroke["max"] != stroke["min"] else "") + " samples")
    if rate_hz is not None:
        stroke_line += f", sampled at {rate_hz:g} Hz (sensor.sample_rate, the offsets.csv stamp)"
    elif rates_hz and all(r is not None for r in rates_hz.values()):
        stroke_line += (", at different sensor rates ("
                        + ", ".join(f"`{d}`: {r:g} Hz" for d, r in rates_hz.items()) + ")")
    else:  # (the published format records no rate, nor does an older offsets.csv stamp)
        stroke_line += ", at a sensor rate the data do not record"
    stroke_line += ("; a scenario whose strokes leave that range is warned of "
                    "(`stroke_samples` in training.json)")
    if scenario is None:
        scenario_line = ""
    else:
        where = (f"`{scenario['file']}`" if scenario.get("file") else "the packaged default.yaml")
        sha = scenario.get("sha256")
        scenario_line = (f"\n- Scenario: `{scenario.get('name')}` of {where}"
                         + (f" (sha256 {sha})" if sha else "") + ".")
    member_line = ""
    if k > 1:
        member_line = (f"- Ensemble of {k} TCNs trained on the same series with seeds derived "
                       f"from seed {train_config.seed} (`perception.cv.member_seed`); predictions "
                       "average the members' softmax probabilities. Members alone on the "
                       "validation split: "
                       + ", ".join(f"{100 * a:.2f} %" for a in member_acc) + ".\n")
    session_line = ""
    transitions = getattr(model0, "session_transitions", None)
    if transitions is not None:
        session_line = (
            "- Session transitions (`perception/sessions.py`): one learned label-transition "
            "matrix per recording session of the training side ("
            + ", ".join(f"`{s}`" for s in sorted([transitions["anchor"],
                                                  *transitions["transitions"]]))
            + f"); the TCN's classes are on the scale of `{transitions['anchor']}` (the anchor, "
            "identity), and a series of a listed session is reported in that session's labels "
            "(`session_transitions.json`). Strokes of other sessions, and live strokes unless "
            "the scenario names their session (`perception.session`), read on the anchor's "
            "scale.\n")
    pseudo_line = ""
    if pseudo is not None:
        pseudo_line = (
            f"- Self-training (`perception/pseudo.py`): a teacher ({k} TCN(s), same recipe, "
            "trained on the training side only) labelled the unlabelled series of "
            + names_of(f"`{d}`" for d in pseudo["folders"])
            + f" ({pseudo['n_unlabeled']} series; {pseudo['excluded']} copies of labelled series "
            f"dropped); the {pseudo['kept']} with top probability >= {pseudo['threshold']} "
            f"(per status -n..n: {pseudo['class_counts']}) joined the training side with the "
            "teacher's label, and the saved model is a student trained from scratch on both. "
            f"Teacher alone on the validation split: {100 * pseudo['teacher_val_accuracy']:.2f} %"
            f" ({pseudo['teacher_seconds']:.0f} s, included in the training time).\n")
    def misread_text(report, csv_name, limit=30):
        wrong = misread(report)
        if not wrong:
            return ""
        lines = [f"- `{_portable(row['file'])}` ({row['session']}): true {row['true']:+d}, read "
                 f"{row['predicted']:+d} (p = {max(row['p']):.2f})" for row in wrong[:limit]]
        if len(wrong) > limit:
            lines.append(f"- ... {len(wrong) - limit} more")
        return (f"\nSeries misread out of fold (all rows with probabilities: `{csv_name}`):\n\n"
                + "\n".join(lines) + "\n")

    def excluded(field):
        return summary[field].get("synthetic_excluded") or 0

    def recipe(field):
        return (f"the recipe without its {excluded(field)} synthetic series" if excluded(field)
                else "the same recipe")

    def excluded_text(field):
        if not excluded(field):
            return ""
        return (f"The saved model also trained on {excluded(field)} synthetic series that no "
                "cross-validation model saw (the CV uses the --data series only): the figures "
                "are of the recipe without them.\n\n")

    cv_text = ""
    if cv_report is not None:
        cv_text = ("\n## Cross-validation estimate ("
                   + (f"{recipe('cv')}, all labelled recordings" if excluded("cv")
                      else "the same recipe, all labelled series")
                   + ")\n\n" + excluded_text("cv")
                   + "```\n" + format_cv(cv_report) + "\n```\n"
                   + misread_text(cv_report, "cv_predictions.csv"))
    if session_report is not None:
        cv_text += (f"\n## A new recording session (leave-one-session-out, "
                    f"{recipe('cv_sessions')})\n\n" + excluded_text("cv_sessions")
                    + "```\n" + format_cv(session_report) + "\n```\n")
    if blocks_report is not None:
        cv_text += (f"\n## Strokes away from the trained ones (blocked CV, "
                    f"{recipe('cv_blocks')})\n\n" + excluded_text("cv_blocks")
                    + "```\n" + format_cv(blocks_report) + "\n```\n")
    ran = [field for field, _ in CV_FIELDS if field in summary]
    if train_config.select == "last":
        spread = (f"each validation series is {100 / conf.sum():.1f} % of the figure above, so "
                  "expect a few points of spread between splits")
        if not ran:
            caveat = ("The validation split chose no epoch (a fixed epoch count, the final "
                      f"weights kept), but it is one split: {spread}.")
        else:
            inside = max(summary[field].get("contains_validation_series") or 0
                         for field in ran)
            caveat = ("The validation split chose no epoch (a fixed epoch count, the final "
                      "weights kept). The cross-validation below chose nothing either, but it "
                      "held out every series the validation split is drawn from, these "
                      f"{inside} validation series included (`contains_validation_series` in "
                      "training.json): where this recipe was chosen by comparing CV figures, the validation split took "
                      "part in that choice and is no untouched hold-out. The cross-validation "
                      f"figure is the estimate to quote; {spread}.")
    else:
        caveat = ("The epoch was picked by this validation split's macro-F1 (early stopping), so "
                  "the figure above is somewhat optimistic for unseen recordings.")
    files_cv = "".join(f", `{name}`" for name in prediction_files)
    files_maps = ", `session_transitions.json` (the session label maps)" \
        if transitions is not None else ""
    syn_dup_text = f", {synthetic_duplicates} of them twin series" if synthetic_duplicates \
        else ""
    coverage = ""
    if missing or unvalidated:  # (a figure over the classes present only: say so where read)
        k_train = int((counts_train > 0).sum())
        k_val = int((counts_val > 0).sum())
        sides = (f"trained and validated on {k_train}" if k_val == k_train
                 else f"trained on {k_train} and validated on {k_val}")

        def listed(statuses):
            return ", ".join(labels[s + n] for s in statuses)

        gaps = ([f"no training series of {listed(missing)}"] if missing else []) + \
            ([f"no validation series of {listed(unvalidated)}"] if unvalidated else [])
        coverage = (f"\n{sides[0].upper()}{sides[1:]} of {2 * n + 1} classes; "
                    + "; ".join(gaps) + ": the figures cover the classes validated"
                    + (", the model never reads those it was not trained on." if missing
                       else "."))
    card = f"""# TCN tactile classifier — model card

Trained by this project's own command (`perception/cmd_train.py`):

```
{command}
```

- Seed: {train_config.seed}; ffc-twin {prov["ffc_twin_version"]}, drake {prov["drake_version"]},
  torch {torch.__version__} CPU, {threads} thread(s); trained in
  {result.seconds:.0f} s; {selection}.{scenario_line}
{member_line}{session_line}{pseudo_line}- Model: TCN, channels {cfg0.channels}, kernel {cfg0.kernel_size},
  dilations {cfg0.dilations}, dropout {cfg0.dropout},
  {count_parameters(model0)} parameters per member; input (N, {cfg0.length}, 3) raw
  counts{' normalised per channel (training-set mean/std)' if cfg0.normalize else ' (no normalisation)'};
  series truncated to the first {cfg0.length} samples, shorter ones padded with
  their last sample ({padded_n} of the {len(train_set) + len(valid_set)} padded; {repaired_n} NaN/inf
  sample(s) repaired by interpolation).
- Data: {data_line};
  identical series kept once ({duplicates} duplicate(s) dropped{syn_dup_text}); stratified split, a fraction
  {train_config.val_fraction} of each class held out for validation. No member saw the
  validation series (list with content hashes: `split.json`). {synthetic_line}
- Labels: {width_line}
- Strokes: {stroke_line}.
- Augmentation (training only): gain jitter ±{train_config.gain_jitter}, offset jitter
  ±{train_config.offset_jitter} counts, noise σ {train_config.noise_std} counts, time shift
  ±{train_config.max_shift} samples; label smoothing {train_config.label_smoothing}; mixup
  {train_config.mixup or 'off'}; AdamW lr
  {train_config.lr}, weight decay {train_config.weight_decay}, batch {train_config.batch_size},
  cosine schedule.

## Validation ({domain} series never trained on)

Accuracy **{100 * np.trace(conf) / conf.sum():.2f} %** ({int(np.trace(conf))}/{int(conf.sum())}),
macro-F1 {val_f1:.4f}.{coverage}

| status | train series | validation series | validation accuracy |
|---|---|---|---|
{rows}

Validation confusion (rows = true, columns = predicted):

| | {' | '.join(names)} |
|---|{'---|' * len(names)}
{conf_rows}

{caveat}
{cv_text}
Files: `model.safetensors` (weights{', all members' if k > 1 else ''}), `config.json` (TcnConfig),
`training_curve.csv` (per member), `validation_confusion.json`, `split.json`, `training.json`{files_maps}{files_cv}.
"""
    write_card(out / "MODEL_CARD.md", card)
    return summary


# training.json's field of each cross-validation report and the CSV of its out-of-fold
# predictions (stratified --cv, --cv-sessions, --cv-blocks).
CV_FIELDS = (("cv", "cv_predictions.csv"), ("cv_sessions", "cv_sessions_predictions.csv"),
             ("cv_blocks", "cv_blocks_predictions.csv"))
# What `save_training` writes into a model folder (some only with CV or session maps): an
# existing one is not overwritten without --force.
TRAINING_OUTPUTS = ("model.safetensors", "config.json", "training_curve.csv",
                    "validation_confusion.json", "split.json", "training.json", "MODEL_CARD.md",
                    "session_transitions.json", "cv_predictions.csv",
                    "cv_sessions_predictions.csv", "cv_blocks_predictions.csv")
# Files in a model folder that describe the weights trained before: a retraining over the folder
# removes them rather than leave them beside new weights (the memory module would read the old
# model's p(z|s) as the new one's).
STALE_AFTER_RETRAINING = ("cv_predictions.csv", "cv_sessions_predictions.csv",
                          "cv_blocks_predictions.csv",
                          "perception_matrix.json", "perception_matrix_new_session.json")
# Any other p(z|s) export a user wrote beside the model (`perception export --out
# MODEL/perception_matrix_<name>.json`) counted the old weights' errors too.
STALE_EXPORT_PATTERN = "perception_matrix*.json"


def stale_files(out) -> list[str]:
    """The names of the files in model folder `out` that a retraining makes stale:
    `STALE_AFTER_RETRAINING` and every `STALE_EXPORT_PATTERN` export, sorted."""
    out = Path(out)
    names = set(STALE_AFTER_RETRAINING) | {p.name for p in out.glob(STALE_EXPORT_PATTERN)}
    return sorted(name for name in names if (out / name).is_file())


def model_files(out) -> list[str]:
    """The names of what a model folder `out` holds of a trained model: the `TRAINING_OUTPUTS`
    there and its `stale_files` (a folder holding only a user's perception_matrix.json counts:
    a retraining would remove it). Not the lock or hidden staging folders of a run."""
    out = Path(out)
    return [name for name in dict.fromkeys(TRAINING_OUTPUTS + tuple(stale_files(out)))
            if (out / name).exists() or (out / name).is_symlink()]


class ModelSwapError(OSError):
    """The swap of `replace_model` failed and could not be undone: the model folder holds part
    of the old model and part of the new one (the message says which, and where the rest is)."""


def replace_model(out, write: Callable[[Path], dict],
                  on_replaced: Callable[[dict, list[str], Path | None], None] | None = None,
                  force: bool = True) -> dict:
    """Put a retrained model into folder `out` in place of the one there, in one step.

    `write(stage)` writes the whole new model (`save_training`) into a hidden staging folder
    inside `out` (same file system, so the moves are renames) and returns its summary. Only
    then, with Ctrl-C and SIGTERM held: without `force`, a model found in `out` now
    (`model_files`: written meanwhile by a process that took no lock; the caller checked at its
    start) is kept, FileExistsError naming it and nothing moved; an unmarked MODEL_CARD.md is
    set aside (`set_aside_unmarked_card`); the old model's files (its `TRAINING_OUTPUTS`, and
    the `stale_files` that describe its weights: p(z|s) exports, CV predictions) move into a
    hidden backup folder beside the staging one; the new files move in; the backup is removed
    and `on_replaced(summary, removed, aside)` reports it (so a Ctrl-C in the swap cannot cut
    off the report of a model already in place). A kill -9 inside the swap leaves its marker
    (`perception.model.SWAP_MARKER`, naming the backup), so no loader takes the half-moved
    folder; without `force` such a folder is refused (FileExistsError), with it replaced and
    the backup removed. A failure or interrupt before the swap leaves
    `out` as it was, byte for byte, and the staging folder removed. So does an OSError in the
    swap (a file that cannot be moved): the files moved so far are moved back first. Every
    OSError names the file in `out` (or `out`, when the system named none); one whose undoing
    failed too is a ModelSwapError saying what `out` holds and keeping the backup."""
    from twin.cli_common import staging_folder

    out = Path(out)
    created = not out.exists()
    try:
        with staging_folder(out, ".training-") as stage:
            summary = _stage_and_swap(out, stage, write, on_replaced, force)
    finally:
        if created and out.is_dir() and not any(out.iterdir()):  # nothing moved in
            out.rmdir()
    return summary


def _stage_and_swap(out: Path, stage: Path, write, on_replaced, force: bool) -> dict:
    """replace_model's work inside its staging folder: the new model written there, then the
    swap with interrupts held."""
    import errno
    import shutil

    from perception.model import SWAP_MARKER, interrupted_swap
    from twin.cli_common import interrupts_held, staged_error

    card = card_to_merge(out)
    try:
        if card.is_file() and _has_markers(card.read_text(encoding="utf-8")):
            # write_card merges the generated part into it, keeping what a person wrote
            shutil.copy2(card, stage / "MODEL_CARD.md")
        summary = write(stage)
    except OSError as e:
        named = staged_error(e, stage, out)
        if named is e:
            raise  # about another path than the new model's files
        raise named from e
    new = sorted(p.name for p in stage.iterdir())
    with interrupts_held():
        if not force and interrupted_swap(out):
            raise FileExistsError(errno.EEXIST, "an interrupted `perception train` swap was "
                                  "left there, written meanwhile by a process that took no "
                                  "lock: --force to replace it", str(out / SWAP_MARKER))
        earlier = [] if force else model_files(out)
        if earlier:
            raise FileExistsError(errno.EEXIST, "a model appeared there during this run, "
                                  "written by a process that took no lock: give another --out, "
                                  "or --force to replace it", str(out / earlier[0]))
        removed, aside = _swap(out, stage, new)
        if on_replaced is not None:
            on_replaced(summary, removed, aside)
    return summary


def _move(src: Path, dst: Path, named: Path) -> None:
    """os.replace(src, dst); its OSError names `named` (the path in the model folder: one of
    the two is a hidden staging or backup path, which says nothing to the user)."""
    try:
        os.replace(src, dst)
    except OSError as e:
        raise OSError(e.errno, e.strerror or str(e), str(named)) from e


BACKUP_PREFIX = ".training-backup-"


def card_to_merge(out) -> Path:
    """The MODEL_CARD.md a retraining into `out` merges its generated part into: `out`'s, or,
    where a swap cut short (`perception.model.SWAP_MARKER`) had moved it to its backup and not
    yet brought the new one in, the backup's (its hand-written lines are the folder's)."""
    from perception.model import SWAP_MARKER, interrupted_swap_backup

    card = Path(out) / "MODEL_CARD.md"
    if card.exists() or not (Path(out) / SWAP_MARKER).exists():
        return card
    backup = interrupted_swap_backup(out)
    return card if backup is None or not (backup / card.name).is_file() else backup / card.name


def _mark_swap(out: Path, backup: Path | None) -> None:
    """Write `out`'s SWAP_MARKER, naming `backup` (or none). (Written in place: a kill while
    writing it, before any rename, leaves a marker that names no backup, and the loaders'
    refusal asks for the rerun with --force that a whole folder did not need; harmless.)"""
    from perception.model import SWAP_MARKER

    text = ("# `ffc-twin perception train` (pid {}) is moving a new model into this folder; left "
            "here, the move was cut short (kill -9) and no loader takes the folder. The previous "
            "model's files are in the folder below (none: there was none)\n{}\n").format(
                os.getpid(), backup.name if backup is not None else "none")
    try:
        (out / SWAP_MARKER).write_text(text, encoding="utf-8")
    except OSError as e:
        try:  # (a full disk: begun, not written; the folder is whole, nothing moved yet)
            (out / SWAP_MARKER).unlink(missing_ok=True)
        except OSError:
            pass
        raise OSError(e.errno, e.strerror or str(e), str(out / SWAP_MARKER)) from e


def _remove_dead_backups(out: Path) -> None:
    """Remove the `BACKUP_PREFIX` folders that dead runs left in `out` (a swap killed after
    its marker went, or an interrupted one's that this swap replaced; not a live process's).
    (twin.cli_common.staging_folder's cleanup of dead runs' `.training-*` folders reads
    `backup` where their pid is, and leaves them.)"""
    import shutil

    from twin.cli_common import dead_pid

    for old in out.glob(f"{BACKUP_PREFIX}*"):
        pid = old.name[len(BACKUP_PREFIX):].split("-", 1)[0]
        if old.is_dir() and not old.is_symlink() and dead_pid(pid):
            shutil.rmtree(old, ignore_errors=True)


def _swap(out: Path, stage: Path, new: list[str]) -> tuple[list[str], Path | None]:
    """The old model in `out` replaced by the files `new` of `stage` (interrupts held by the
    caller): (the stale files removed, where an unmarked card went or None). The old files go
    to a hidden backup folder first, then the new ones move in; on an OSError every move made
    is undone (the new files back to `stage`, the old ones from the backup) and the error
    raised again, `out` as it was; a failure of that undoing is a ModelSwapError.

    A `SWAP_MARKER` naming the backup is put into `out` before the first rename and removed
    after the last, so a kill -9 between them leaves a folder every loader refuses
    (`perception.model.check_whole`), naming where the previous model is. A swap into a folder
    that already holds one (an earlier swap cut short) keeps that marker, which names the last
    whole model's backup; once this swap's model is in place the marker goes, then the
    backups, and those of dead runs (`_remove_dead_backups`)."""
    import errno
    import shutil
    import tempfile

    from perception.model import SWAP_MARKER, interrupted_swap_backup

    marker = out / SWAP_MARKER
    interrupted = marker.exists() or marker.is_symlink()
    earlier_backup = interrupted_swap_backup(out) if interrupted else None
    removed = stale_files(out)
    # Everything that leaves `out`: the new model's names are replaced, the rest of the old
    # model's (an old model's session maps or CV predictions) and its stale exports go.
    old = model_files(out)
    for name in old:  # (a folder under a model file's name is a user's: never moved or removed)
        if (out / name).is_dir() and not (out / name).is_symlink():
            raise IsADirectoryError(errno.EISDIR, "a folder where the model's file goes: move it "
                                    "away, or give another --out", str(out / name))
    card = out / "MODEL_CARD.md"
    aside = None
    backup = None
    backed, placed = [], []  # names moved out of `out` into the backup; into `out` from stage
    marked = False  # this swap put the marker in
    try:
        if old:
            # hidden, beside the staging folder (the same file system: the moves are renames)
            backup = Path(tempfile.mkdtemp(prefix=f"{BACKUP_PREFIX}{os.getpid()}-", dir=out))
        if not interrupted:  # (before the first rename, the card's set aside included)
            _mark_swap(out, backup)
            marked = True
        aside = set_aside_unmarked_card(card)
        old = [name for name in old if not (aside is not None and name == card.name)]
        for name in old:
            _move(out / name, backup / name, out / name)
            backed.append(name)
        for name in new:
            _move(stage / name, out / name, out / name)
            placed.append(name)
    except OSError as e:
        try:
            while placed:
                _move(out / placed[-1], stage / placed[-1], out / placed[-1])
                placed.pop()
            while backed:
                _move(backup / backed[-1], out / backed[-1], out / backed[-1])
                backed.pop()
            if aside is not None:
                _move(aside, card, card)
                aside = None
        except OSError as undo:
            left = [name for name in old if name not in backed]
            holds = "; ".join(part for part in (
                f"the new model's {', '.join(placed)}" if placed else "",
                f"the old model's {', '.join(left)}" if left else "",
                f"the old hand-written card as {aside.name}" if aside is not None else "")
                if part)
            if backup is not None and not backed:
                shutil.rmtree(backup, ignore_errors=True)
            raise ModelSwapError(
                e.errno, f"{e.strerror or e}, and undoing the swap failed too ({undo.filename}: "
                f"{undo.strerror or undo}): {out} now holds {holds or 'no model file'}"
                + (f"; the old model's {', '.join(backed)} are in {backup} (move them back by "
                   "hand)" if backed else "")
                + (f"; no loader takes the folder while {marker} is there (remove it once "
                   "the folder holds one model)" if marked or interrupted else ""),
                e.filename) from e
        if marked:  # `out` as it was: unmarked (an earlier swap's marker stays)
            marker.unlink(missing_ok=True)
        if backup is not None:
            shutil.rmtree(backup, ignore_errors=True)
        raise
    # The new model is in place, whole: the marker goes first (a kill after it leaves only a
    # hidden backup, removed by the next swap here), then the old model's files.
    marker.unlink(missing_ok=True)
    for folder in (backup, earlier_backup):
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)
    _remove_dead_backups(out)
    return removed, aside


def hand_written_card_lines(path) -> int:
    """Lines of an existing MODEL_CARD.md outside its generated part (what a person wrote,
    which a retraining keeps: it may describe the model trained before)."""
    if not Path(path).is_file():
        return 0
    old = Path(path).read_text(encoding="utf-8")
    if not _has_markers(old):
        return 0
    outside = old[:old.index(CARD_BEGIN)] + old[old.index(CARD_END) + len(CARD_END):]
    return sum(1 for line in outside.splitlines()[1:] if line.strip())  # the title kept too


# The part of MODEL_CARD.md that training writes lies between these lines; what a person wrote
# around them (a title, notes on the errors, how the recipe was chosen) survives a retraining.
CARD_BEGIN = "<!-- written by `ffc-twin perception train`: replaced when retrained -->"
CARD_END = "<!-- end of the part written by `ffc-twin perception train` -->"


def _has_markers(text: str) -> bool:
    """Whether `text` holds the generated part's markers in order (a card write_card merges
    into; any other is replaced whole)."""
    return CARD_BEGIN in text and CARD_END in text and text.index(CARD_BEGIN) < text.index(CARD_END)


def set_aside_unmarked_card(path) -> Path | None:
    """Move an existing MODEL_CARD.md that write_card would replace whole (no markers, or
    swapped: a card a person wrote) to MODEL_CARD.previous.md, so a retraining loses no notes;
    where it went, or None."""
    path = Path(path)
    if not path.is_file():
        return None
    text = path.read_text(encoding="utf-8")
    if not text.strip() or _has_markers(text):
        return None
    aside, k = path.with_name(path.stem + ".previous" + path.suffix), 1
    while aside.exists():  # an earlier one set aside stays too
        aside, k = path.with_name(f"{path.stem}.previous{k}{path.suffix}"), k + 1
    os.replace(path, aside)
    return aside


def write_card(path: Path, card: str) -> None:
    """Write a generated card (title line, then body): into the markers of an existing card,
    keeping the text outside them; otherwise as a new card with the markers."""
    title, _, body = card.partition("\n")
    generated = f"{CARD_BEGIN}\n{body.strip()}\n{CARD_END}"
    old = path.read_text(encoding="utf-8") if path.is_file() else ""  # (as written below)
    if _has_markers(old):
        text = old[:old.index(CARD_BEGIN)] + generated + old[old.index(CARD_END) + len(CARD_END):]
    else:
        text = f"{title}\n\n{generated}\n"
    # A folder named by a path that is no UTF-8 (`lat\xe4n`: lone surrogates '\udce4' in
    # Python) is written as the escape `\udce4`: a strict encoder refused the card after the
    # whole training, and the model was lost with it. (The JSON files need nothing: json.dumps
    # escapes them, and json.loads gives the path back.)
    path.write_text(text, encoding="utf-8", errors="backslashreplace")


def _portable(path) -> str:
    """A file path relative to the working directory when below it or a sibling of it, as the
    published data are (`../shared/...`: no home paths in cards), else as given (`/tmp/x`, not
    `../../tmp/x`)."""
    import os

    try:
        rel = os.path.relpath(path)
    except ValueError:
        return str(path)
    # at most one level up: further up, the absolute path says more than a chain of `..`
    return rel if not rel.startswith(os.path.join(os.pardir, os.pardir)) else str(path)

"""Self-training on unlabelled recordings (pseudo-labels from a teacher ensemble).

`self_train(train_set, valid_set, tcn_config, cfg, members, unlabeled, threshold)`:

1. a *teacher* of `members` TCNs is trained on `train_set` only (seeds `perception.cv.member_seed`
   of the training seed, fold and repeat, exactly as plain training);
2. the teacher labels the `unlabeled` series (mean of the members' softmax probabilities); a
   series is kept when its top probability is >= `threshold`, with the teacher's arg-max as its
   label. Unlabelled series identical (by content hash) to a labelled series are dropped first
   (`exclude_hashes`, by default both sides of the split): a held-out recording must never
   train the student under any label, and a training one already has its true label;
3. a *student* of `members` TCNs (seeds derived from the teacher's, `STUDENT_SEED_OFFSET`) is
   trained from scratch on `train_set` + the kept pseudo-labelled series, with the same recipe.

The student is the model. Held-out series are never seen by the teacher or the student, so the
validation split / cross-validation folds stay honest (`perception.cv.cross_validate` runs the
whole procedure inside each fold).
"""

import dataclasses as dc
import math
from collections.abc import Callable

import numpy as np

from perception.data import Dataset, concat

STUDENT_SEED_OFFSET = 1000  # member index offset of the student's seeds (teacher uses 0..K-1)


def check_threshold(threshold) -> float:
    """`threshold` as a float in (0, 1]; anything else raises ValueError naming the value."""
    try:
        t = float(threshold)
    except (TypeError, ValueError):
        raise ValueError(f"pseudo-label threshold {threshold!r} is not a number") from None
    if not (math.isfinite(t) and 0.0 < t <= 1.0):
        raise ValueError(f"pseudo-label threshold {threshold!r} must lie in (0, 1] (the "
                         "teacher's top class probability needed to keep an unlabelled series)")
    return t


@dc.dataclass
class PseudoLabels:
    dataset: Dataset  # the kept unlabelled series with their pseudo-labels
    offered: int  # unlabelled series considered (after dropping the excluded ones)
    excluded: int  # unlabelled series dropped because they equal a labelled series
    class_counts: list[int]  # kept per status -n..n
    mean_confidence: float  # mean top probability of the kept series (nan if none)

    def summary(self) -> dict:
        return {"offered": self.offered, "excluded": self.excluded, "kept": len(self.dataset),
                "class_counts": self.class_counts,
                "mean_confidence": None if math.isnan(self.mean_confidence)
                else round(float(self.mean_confidence), 4)}


def pseudo_label(models, unlabeled: Dataset, threshold: float, *,
                 exclude_hashes=()) -> PseudoLabels:
    """Label `unlabeled` with the ensemble `models`; keep top probability >= `threshold`."""
    from perception.cv import member_probs

    threshold = check_threshold(threshold)
    if not models:
        raise ValueError("pseudo-labelling needs at least one teacher model")
    cfg = models[0].config
    if unlabeled.length != cfg.length:
        raise ValueError(f"unlabelled series length {unlabeled.length} differs from the "
                         f"teacher's TcnConfig.length {cfg.length}")
    excluded = set(exclude_hashes)
    offer = [i for i, h in enumerate(unlabeled.hashes or [None] * len(unlabeled))
             if h is None or h not in excluded]
    pool = unlabeled.subset(offer)
    nc, n = cfg.n_classes, cfg.n
    if len(pool):
        probs = member_probs(models, pool.series, pool.sessions()).mean(0)
        conf = probs.max(1)
        keep = np.flatnonzero(conf >= threshold)
        labels = probs.argmax(1)[keep].astype(np.int64) - n
    else:
        conf = np.zeros(0)
        keep = np.zeros(0, dtype=np.int64)
        labels = np.zeros(0, dtype=np.int64)
    kept = pool.subset(keep)
    kept = dc.replace(kept, labels=labels, n=n)
    return PseudoLabels(dataset=kept, offered=len(pool), excluded=len(unlabeled) - len(pool),
                        class_counts=np.bincount(labels + n, minlength=nc).tolist(),
                        mean_confidence=float(conf[keep].mean()) if len(keep) else float("nan"))


@dc.dataclass
class SelfTrainResult:
    students: list  # TrainResult per student member (the model)
    teachers: list  # TrainResult per teacher member
    pseudo: PseudoLabels


def self_train(train_set: Dataset, valid_set: Dataset, tcn_config, cfg, members: int,
               unlabeled: Dataset, threshold: float, *, fold: int = 0, repeat: int = 0,
               exclude_hashes=None, log: Callable[[str], None] | None = None,
               on_member: Callable | None = None, on_epoch: Callable | None = None,
               epoch_iter: Callable | None = None) -> SelfTrainResult:
    """Teacher on `train_set`, pseudo-labels on `unlabeled`, student on both (module doc).

    `exclude_hashes`: series that must not train under a pseudo-label (default: every series
    of `train_set` and `valid_set`; cross-validation passes all labelled series). `on_member`/`on_epoch`/`epoch_iter` apply to the
    student (the model that is kept).
    """
    from perception.cv import train_members

    threshold = check_threshold(threshold)
    if unlabeled.labels is not None:
        raise ValueError("self-training needs an unlabelled set (labels None)")
    teachers = train_members(train_set, valid_set, tcn_config, cfg, members, fold=fold,
                             repeat=repeat)
    if exclude_hashes is None:
        exclude_hashes = set(train_set.hashes) | set(valid_set.hashes)
    pseudo = pseudo_label([t.model for t in teachers], unlabeled, threshold,
                          exclude_hashes=exclude_hashes)
    if log:
        log(f"pseudo-labels: kept {len(pseudo.dataset)} of {pseudo.offered} unlabelled series "
            f"(top probability >= {threshold}; {pseudo.excluded} copies of labelled series "
            f"dropped), per status {pseudo.class_counts}")
    grown = concat(train_set, pseudo.dataset) if len(pseudo.dataset) else train_set
    students = train_members(grown, valid_set, tcn_config, cfg, members, fold=fold,
                             repeat=repeat, on_member=on_member, on_epoch=on_epoch,
                             epoch_iter=epoch_iter, member_offset=STUDENT_SEED_OFFSET)
    return SelfTrainResult(students=students, teachers=teachers, pseudo=pseudo)

"""Saving, loading and running a trained TCN: `load_model(model_dir)` -> `Classifier`.

A model folder holds `model.safetensors` (the state dict, pickle-free) and `config.json`
(`TcnConfig`); training adds its curve, validation confusion, split and model card.
`model_dir` None or "" means the model shipped in `perception/default_model/`.
"""

from importlib import resources
from pathlib import Path

import numpy as np
import torch

from perception.data import fix_length, repair_bad_samples
from perception.tcn import CONFIG_NAME, LastStepTcn, Tcn, TcnConfig, inference_copy

WEIGHTS_NAME = "model.safetensors"


class ModelError(ValueError):
    """A model folder that cannot be loaded; the message names the folder/file."""


def default_model_dir() -> Path:
    return Path(str(resources.files("perception.default_model")))


def resolve_model_dir(model_dir=None) -> Path:
    return default_model_dir() if model_dir in (None, "") else Path(model_dir)


def save_tcn(model: Tcn, model_dir) -> Path:
    from safetensors.torch import save_file

    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    save_file(state, str(model_dir / WEIGHTS_NAME), metadata={"format": "pt"})
    model.config.save(model_dir / CONFIG_NAME)
    return model_dir


def load_tcn(model_dir=None) -> Tcn:
    """The Tcn of a model folder, in eval mode."""
    from safetensors.torch import load_file

    model_dir = resolve_model_dir(model_dir)
    weights = model_dir / WEIGHTS_NAME
    if not model_dir.is_dir():
        raise ModelError(f"{model_dir}: model folder not found")
    if not weights.is_file():
        hint = (" (the default model is not trained yet: run `ffc-twin perception train ... "
                "--out perception/default_model`)" if model_dir == default_model_dir() else "")
        raise ModelError(f"{weights}: weights not found{hint}")
    try:
        config = TcnConfig.load(model_dir / CONFIG_NAME)
    except (ValueError, FileNotFoundError) as e:
        raise ModelError(str(e)) from None
    model = Tcn(config)
    try:
        state = load_file(str(weights))
    except Exception as e:  # safetensors raises its own error types
        raise ModelError(f"{weights}: cannot read weights: {e}") from None
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise ModelError(f"{weights}: weights do not match {model_dir / CONFIG_NAME}: {e}") \
            from None
    model.eval()
    return model


class Classifier:
    """Batched inference of a trained TCN on tactile series.

    `predict(series_batch)` takes a (T, 3) or (N, T, 3) array, or a list of (L_i, 3) arrays of any
    length; NaN samples are repaired and lengths fixed with the loader's policy
    (`perception.data`). It returns (z, probs): z (N,) int64 statuses in -n..n and probs (N, 7)
    float32 class probabilities (columns = statuses -n..n). Runs under torch.inference_mode
    (no_grad without autograd bookkeeping) on the
    current `torch.get_num_threads()` threads (it never changes that setting).
    """

    def __init__(self, model: Tcn, model_dir=None, batch_size: int = 4096):
        self.model = inference_copy(model)
        self.fast = LastStepTcn(model)
        self.config = model.config
        self.model_dir = None if model_dir is None else str(model_dir)
        self.batch_size = int(batch_size)

    @property
    def n(self) -> int:
        return self.config.n

    @property
    def statuses(self) -> np.ndarray:
        return np.arange(-self.n, self.n + 1)

    def prepare(self, series_batch) -> np.ndarray:
        """(N, T, 3) float32 array at the model's length from any accepted input."""
        length = self.config.length
        c = self.config.in_channels
        if isinstance(series_batch, np.ndarray) or torch.is_tensor(series_batch):
            arr = np.asarray(series_batch, dtype=np.float64)
            if arr.ndim == 2:
                arr = arr[None]
            if arr.ndim != 3 or arr.shape[2] != c:
                raise ValueError(f"series batch must be (T, {c}) or (N, T, {c}), got {arr.shape}")
            items = list(arr) if arr.shape[1] != length or not np.isfinite(arr).all() else None
            if items is None:
                return arr.astype(np.float32)
        else:
            items = [np.asarray(s, dtype=np.float64) for s in series_batch]
        out = np.empty((len(items), length, c), dtype=np.float32)
        for i, s in enumerate(items):
            if s.ndim != 2 or s.shape[1] != c or s.shape[0] < 1:
                raise ValueError(f"series {i}: shape {s.shape}, expected (L, {c})")
            if not np.isfinite(s).all():
                s = repair_bad_samples(s)
            out[i], _ = fix_length(s, length)
        return out

    def logits(self, series_batch) -> np.ndarray:
        x = self.prepare(series_batch)
        chunks = []
        # inference_mode: no_grad without autograd bookkeeping (the outputs go straight to numpy)
        with torch.inference_mode():
            for start in range(0, x.shape[0], self.batch_size):
                chunks.append(self.fast(torch.from_numpy(x[start:start + self.batch_size])))
        if not chunks:
            return np.zeros((0, self.config.n_classes), dtype=np.float32)
        return torch.cat(chunks).numpy()

    def predict(self, series_batch):
        logits = self.logits(series_batch)
        shifted = logits - logits.max(axis=1, keepdims=True)
        e = np.exp(shifted)
        probs = (e / e.sum(axis=1, keepdims=True)).astype(np.float32)
        z = probs.argmax(axis=1).astype(np.int64) - self.n
        return z, probs


def load_model(model_dir=None) -> Classifier:
    """A Classifier for a model folder (None/"" = the shipped default model)."""
    path = resolve_model_dir(model_dir)
    return Classifier(load_tcn(path), model_dir=path)

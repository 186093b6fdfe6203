"""The study's Temporal Convolutional Network (Bai et al. 2018 TCN blocks, Fig. 4C of the study).

Input: (N, T, 3) float32 tactile counts, time along dim 1, channels x y z along dim 2 (the
layout of the series files). Output: (N, n_classes) logits read from the last time step; class
k is status k - n (class 0 = L3 = -3 ... class 6 = R3 = +3).

Each residual block holds two dilated *causal* 1-D convolutions (weight norm, ReLU, dropout);
a 1x1 convolution adapts the residual where the channel count changes. Causality: the output at
time t depends on inputs at times <= t only (left zero padding, chomped on the right).
"""

import dataclasses as dc
import json
import math
import numbers
from pathlib import Path

import torch
from torch import nn
from torch.nn.utils.parametrizations import weight_norm

CONFIG_NAME = "config.json"
# Upper bounds of the TcnConfig fields that size the network, far beyond the study's net
# (channels 16-64, kernel 4, 3 blocks, dilations 1-4, T = 66): a config.json of channels
# [16, 400000, 64] or kernel_size 2000000 asked for GBs (a DefaultCPUAllocator traceback)
# before its weights were read. MAX_PARAMETERS (the study's net has ~40k) bounds their product:
# 20 M float32 parameters are 80 MB a member.
MAX_CHANNELS = 1024  # per block, and in_channels
MAX_BLOCKS = 16  # len(channels)
MAX_KERNEL_SIZE = 64
MAX_DILATION = 1024
MAX_LENGTH = 1024  # the bound of a scenario's perception.length (twin.scenario)
MAX_CLASSES = 101
MAX_PARAMETERS = 20_000_000


@dc.dataclass
class TcnConfig:
    in_channels: int = 3
    channels: list[int] = dc.field(default_factory=lambda: [16, 32, 64])
    dilations: list[int] = dc.field(default_factory=lambda: [1, 2, 4])
    kernel_size: int = 4
    dropout: float = 0.1
    n_classes: int = 7
    # Fixed series length T the model was trained on (series are truncated/padded to it).
    length: int = 66
    # Per-channel input normalisation (x - mean) / std; off = raw counts as in the study.
    normalize: bool = False
    channel_mean: list[float] = dc.field(default_factory=lambda: [0.0, 0.0, 0.0])
    channel_std: list[float] = dc.field(default_factory=lambda: [1.0, 1.0, 1.0])

    def __post_init__(self):
        self.validate()

    def validate(self):
        def bad(field, why):
            raise ValueError(f"TcnConfig.{field} = {getattr(self, field)!r}: {why}")

        def integer(v):
            return isinstance(v, numbers.Integral) and not isinstance(v, bool)

        def number(v):
            return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)

        for field in ("in_channels", "kernel_size", "n_classes", "length"):
            if not integer(getattr(self, field)):
                bad(field, "must be an integer")
        for field in ("channels", "dilations", "channel_mean", "channel_std"):
            v = getattr(self, field)
            ok = integer if field in ("channels", "dilations") else number
            if not isinstance(v, (list, tuple)) or not all(ok(x) for x in v):
                bad(field, "must be a list of " + ("integers" if ok is integer else "numbers"))
        if not number(self.dropout):
            bad("dropout", "must be a number")
        if not isinstance(self.normalize, bool):
            bad("normalize", "must be true or false")

        if not self.channels or any(int(c) < 1 for c in self.channels):
            bad("channels", "needs one or more positive channel counts")
        if len(self.channels) > MAX_BLOCKS or any(int(c) > MAX_CHANNELS for c in self.channels):
            bad("channels", f"at most {MAX_BLOCKS} blocks of at most {MAX_CHANNELS} channels "
                            "(perception.tcn.MAX_BLOCKS, MAX_CHANNELS)")
        if len(self.dilations) != len(self.channels) or any(int(d) < 1 for d in self.dilations):
            bad("dilations", "needs one positive dilation per block (as many as channels)")
        if any(int(d) > MAX_DILATION for d in self.dilations):
            bad("dilations", f"must be at most {MAX_DILATION} (perception.tcn.MAX_DILATION)")
        if not 1 <= self.kernel_size <= MAX_KERNEL_SIZE:
            bad("kernel_size", f"must lie in 1..{MAX_KERNEL_SIZE} "
                               "(perception.tcn.MAX_KERNEL_SIZE)")
        if not 0.0 <= self.dropout < 1.0:
            bad("dropout", "must lie in [0, 1)")
        if self.n_classes < 2 or self.n_classes % 2 != 1:
            bad("n_classes", "must be an odd number >= 3 (statuses -n..n)")
        if self.n_classes > MAX_CLASSES:
            bad("n_classes", f"must be at most {MAX_CLASSES} (perception.tcn.MAX_CLASSES)")
        if not 1 <= self.in_channels <= MAX_CHANNELS:
            bad("in_channels", f"must lie in 1..{MAX_CHANNELS} (perception.tcn.MAX_CHANNELS)")
        if not 1 <= self.length <= MAX_LENGTH:
            bad("length", f"must lie in 1..{MAX_LENGTH} (perception.tcn.MAX_LENGTH)")
        if self.parameter_count > MAX_PARAMETERS:
            bad("channels", f"with kernel_size {self.kernel_size}: {self.parameter_count} "
                            f"parameters, over the {MAX_PARAMETERS} of "
                            "perception.tcn.MAX_PARAMETERS")
        for field in ("channel_mean", "channel_std"):
            if len(getattr(self, field)) != self.in_channels:
                bad(field, f"needs {self.in_channels} values")
        if any(not s > 0 for s in self.channel_std):
            bad("channel_std", "values must be > 0")

    @property
    def n(self) -> int:
        return self.n_classes // 2

    @property
    def parameter_count(self) -> int:
        """Parameters of `Tcn(self)` (weight norm's g and v, biases, downsamples, head),
        counted without building it."""
        k, total, c_in = int(self.kernel_size), 0, int(self.in_channels)
        for c in (int(c) for c in self.channels):
            # two weight-normed convs (v, g, bias each); a 1x1 downsample where the count changes
            total += c * c_in * k + 2 * c + c * c * k + 2 * c
            if c != c_in:
                total += c * c_in + c
            c_in = c
        return total + c_in * int(self.n_classes) + int(self.n_classes)

    @property
    def receptive_field(self) -> int:
        """Input samples that the last-step output depends on."""
        return 1 + 2 * (self.kernel_size - 1) * sum(self.dilations)

    def to_dict(self) -> dict:
        return dc.asdict(self)

    @classmethod
    def from_dict(cls, data: dict, where: str = "TcnConfig") -> "TcnConfig":
        known = {f.name for f in dc.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"{where}: unknown TcnConfig key(s) {sorted(unknown)}")
        try:
            return cls(**data)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}: {e}") from None

    def save(self, path):
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path) -> "TcnConfig":
        """The config in the JSON file `path` (a model folder's config.json): FileNotFoundError
        where there is none, ValueError naming the file for one that is no regular file
        (checked before it is opened: a FIFO blocked the read for ever), cannot be read, or
        holds no valid config."""
        from perception.data import FileProblem, regular_file_stat

        path = Path(path)
        try:
            there = regular_file_stat(path) is not None
        except FileProblem as e:  # (mode None: a symlink loop, a folder on the way unreadable)
            raise ValueError(e.message(path, "no model config",
                                       reading="cannot read the model config")) from None
        if not there:
            raise FileNotFoundError(f"{path}: model config not found") from None
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: model config not found") from None
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}:{e.lineno}: invalid JSON: {e.msg}") from None
        except UnicodeDecodeError as e:  # a ValueError whose message names no file
            raise ValueError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
        except ValueError as e:  # an integer beyond Python's digit limit (4300)
            raise ValueError(f"{path}: invalid JSON: {e}") from None
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a JSON object")
        return cls.from_dict(data, where=str(path))


class Chomp1d(nn.Module):
    """Drop the `chomp` right-most samples that left+right padding added (keeps causality)."""

    def __init__(self, chomp: int):
        super().__init__()
        self.chomp = chomp

    def forward(self, x):
        return x[:, :, : -self.chomp]


def _causal_conv(c_in, c_out, kernel_size, dilation, normed=True):
    padding = (kernel_size - 1) * dilation
    conv = nn.Conv1d(c_in, c_out, kernel_size, padding=padding, dilation=dilation)
    # The reference TCN's init, applied before weight norm so that g = ||v|| starts consistent.
    nn.init.normal_(conv.weight, 0.0, 0.01)
    if normed:
        conv = weight_norm(conv)
    layers = [conv]
    if padding > 0:
        layers.append(Chomp1d(padding))
    return layers


class TemporalBlock(nn.Module):
    def __init__(self, c_in, c_out, kernel_size, dilation, dropout, normed=True):
        super().__init__()
        self.net = nn.Sequential(
            *_causal_conv(c_in, c_out, kernel_size, dilation, normed), nn.ReLU(),
            nn.Dropout(dropout),
            *_causal_conv(c_out, c_out, kernel_size, dilation, normed), nn.ReLU(),
            nn.Dropout(dropout),
        )
        self.downsample = None
        if c_in != c_out:
            self.downsample = nn.Conv1d(c_in, c_out, 1)
            nn.init.normal_(self.downsample.weight, 0.0, 0.01)
        self.relu = nn.ReLU()

    def forward(self, x):
        res = x if self.downsample is None else self.downsample(x)
        return self.relu(self.net(x) + res)


class Tcn(nn.Module):
    """(N, T, in_channels) -> (N, n_classes) logits from the last time step. `normed`: the
    convolutions under weight norm (training, the saved weights); False: plain weights
    (`inference_copy`)."""

    def __init__(self, config: TcnConfig = None, normed: bool = True):
        super().__init__()
        self.config = config or TcnConfig()
        cfg = self.config
        blocks = []
        c_in = cfg.in_channels
        for c_out, d in zip(cfg.channels, cfg.dilations, strict=True):
            blocks.append(TemporalBlock(c_in, int(c_out), cfg.kernel_size, int(d), cfg.dropout,
                                        normed))
            c_in = int(c_out)
        self.blocks = nn.Sequential(*blocks)
        self.head = nn.Linear(c_in, cfg.n_classes)
        nn.init.normal_(self.head.weight, 0.0, 0.01)
        self.register_buffer("input_mean", torch.tensor(cfg.channel_mean, dtype=torch.float32))
        self.register_buffer("input_std", torch.tensor(cfg.channel_std, dtype=torch.float32))

    def features(self, x):
        """(N, T, C) -> (N, channels[-1], T) per-time-step features (causal)."""
        if x.dim() != 3 or x.shape[2] != self.config.in_channels:
            raise ValueError(f"Tcn input must be (N, T, {self.config.in_channels}), "
                             f"got {tuple(x.shape)}")
        if self.config.normalize:
            x = (x - self.input_mean) / self.input_std
        return self.blocks(x.transpose(1, 2))

    def forward(self, x):
        return self.head(self.features(x)[:, :, -1])


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def inference_copy(model: Tcn) -> Tcn:
    """A separate eval-mode float32 Tcn with plain weights: a weight-normed Tcn's norm folded
    in (same outputs, no per-call norm recomputation), or a copy of such a copy. Built without
    weight norm rather than by removing it, as that leaves weight norm's load hook, a local
    function that cannot be pickled (a Classifier handed to a spawned worker). Not
    `copy.deepcopy`: that of a parametrized module shares state."""
    if not isinstance(model, Tcn):
        raise TypeError(f"inference_copy needs a Tcn, got {type(model).__name__}")
    # (float32 whatever torch's default dtype: the inference paths compute in float32)
    out = Tcn(TcnConfig.from_dict(model.config.to_dict()), normed=False).float()
    with torch.no_grad():
        for name, module in out.named_modules():
            source = model.get_submodule(name)
            # (a weight-normed source's `weight` is its folded g * v / ||v||)
            for attr, tensor in [*module.named_parameters(recurse=False),
                                 *module.named_buffers(recurse=False)]:
                tensor.copy_(getattr(source, attr))
    out.eval()
    for p in out.parameters():
        p.requires_grad_(False)
    return out


class _Gather:
    """Positions (time indices) a layer must produce, and where each conv tap reads them from."""

    @staticmethod
    def taps(out_pos, kernel_size, dilation):
        # conv weight tap j multiplies x[t - (k - 1 - j) * d]
        return [[q - (kernel_size - 1 - j) * dilation for j in range(kernel_size)]
                for q in out_pos]

    @staticmethod
    def regular(idx, available: int) -> tuple[int, int] | None:
        """(start, step) when row q of `idx` (Q, k) is start + q * step + [0, 1, ..., k-1] and
        every tap lies among the `available` positions (no causal padding row): the gather is
        then a strided view, no index copy."""
        t = torch.as_tensor(idx)
        q, k = t.shape
        start = int(t[0, 0])
        step = int(t[1, 0] - t[0, 0]) if q > 1 else 1
        expect = start + step * torch.arange(q)[:, None] + torch.arange(k)[None, :]
        ok = step >= 1 and torch.equal(t, expect) and int(t.max()) < available
        return (start, step) if ok else None

    @staticmethod
    def index(needed, available):
        """Indices of `needed` positions in `available`; negative positions (causal zero
        padding) map to len(available), a zero row the caller appends."""
        where = {p: i for i, p in enumerate(available)}
        return [[where[p] if p >= 0 else len(available) for p in row] for row in needed]


def _strided_taps(x, regular, q: int, k: int):
    """The (..., Q, k * C) tap rows of x (..., P, C) for a `_Gather.regular` index, as one
    strided view (row q = the k * C floats from position start + q * step on), or None when
    the index is irregular or needs the causal padding row: then gather by index."""
    if regular is None:
        return None
    start, step = regular
    c = x.shape[-1]
    x = x.contiguous()
    return x.as_strided(tuple(x.shape[:-2]) + (q, k * c), tuple(x.stride()[:-2]) + (step * c, 1),
                        x.storage_offset() + start * c)


class LastStepTcn(nn.Module):
    """Exact last-step logits of a Tcn that compute only the time steps the head can see.

    The head reads one time step, and each causal conv needs only `kernel_size` earlier
    positions of its input, so each layer is evaluated at the few positions the layers above
    need (1, 4, 7, 16, 19, 40 of the 66 for the study's net) as gather + matmul. Same outputs as
    `Tcn.forward` to float rounding; about 15x fewer multiply-adds. Built for one series length T
    (`config.length`); other lengths go through the full model.
    """

    def __init__(self, model: Tcn, length: int = None):
        super().__init__()
        plain = inference_copy(model)
        cfg = plain.config
        self.config = cfg
        self.length = int(length or cfg.length)
        k = cfg.kernel_size
        # Walk down from the head: positions each block must output.
        specs = []
        out_pos = [self.length - 1]
        for block, d in reversed(list(zip(plain.blocks, cfg.dilations, strict=True))):
            d = int(d)
            mid_pos = sorted({p for row in _Gather.taps(out_pos, k, d) for p in row if p >= 0})
            in_pos = sorted({p for row in _Gather.taps(mid_pos, k, d) for p in row if p >= 0}
                            | set(out_pos))
            specs.append((block, d, in_pos, mid_pos, out_pos))
            out_pos = in_pos
        specs.reverse()
        self.input_positions = specs[0][2]
        self._layers = []
        self._regular = {}
        for i, (block, d, in_pos, mid_pos, out_pos) in enumerate(specs):
            conv1, conv2 = block.net[0], block.net[4 if k > 1 else 3]
            idx1 = _Gather.index(_Gather.taps(mid_pos, k, d), in_pos)
            idx2 = _Gather.index(_Gather.taps(out_pos, k, d), mid_pos)
            res = [in_pos.index(p) for p in out_pos]
            self.register_buffer(f"idx1_{i}", torch.tensor(idx1, dtype=torch.long))
            self.register_buffer(f"idx2_{i}", torch.tensor(idx2, dtype=torch.long))
            # Contiguous taps at a fixed step (all gathers for T >= the receptive field): a
            # strided view instead of an index copy, about half the inference time.
            self._regular[f"idx1_{i}"] = _Gather.regular(idx1, len(in_pos))
            self._regular[f"idx2_{i}"] = _Gather.regular(idx2, len(mid_pos))
            self.register_buffer(f"res_{i}", torch.tensor(res, dtype=torch.long))
            # (Cout, Cin, k) -> (k * Cin, Cout) matching the gathered (tap, channel) layout.
            for name, conv in (("w1", conv1), ("w2", conv2)):
                w = conv.weight.detach().permute(2, 1, 0).reshape(-1, conv.weight.shape[0])
                self.register_buffer(f"{name}_{i}", w.contiguous())
                self.register_buffer(f"{name[0]}b{name[1]}_{i}", conv.bias.detach().clone())
            if block.downsample is not None:
                ds = block.downsample
                self.register_buffer(f"wd_{i}", ds.weight.detach()[:, :, 0].t().contiguous())
                self.register_buffer(f"bd_{i}", ds.bias.detach().clone())
            self._layers.append((i, block.downsample is not None))
        self.register_buffer("head_w", plain.head.weight.detach().t().contiguous())
        self.register_buffer("head_b", plain.head.bias.detach().clone())
        self.register_buffer("input_mean", plain.input_mean.clone())
        self.register_buffer("input_std", plain.input_std.clone())

    def _gather(self, x, name):
        # x (N, P, C) -> (N, Q, k * C) with a zero row for padding positions.
        idx = getattr(self, name)
        q, k = idx.shape
        view = _strided_taps(x, self._regular[name], q, k)
        if view is not None:
            return view
        n, _, c = x.shape
        x = torch.cat([x, x.new_zeros(n, 1, c)], dim=1)
        return x[:, idx.reshape(-1), :].reshape(n, q, k * c)

    def forward(self, x):
        if x.dim() != 3 or x.shape[1] != self.length or x.shape[2] != self.config.in_channels:
            raise ValueError(f"LastStepTcn input must be (N, {self.length}, "
                             f"{self.config.in_channels}), got {tuple(x.shape)}")
        h = x[:, self.input_positions, :]
        if self.config.normalize:
            h = (h - self.input_mean) / self.input_std
        for i, has_ds in self._layers:
            mid = torch.relu(self._gather(h, f"idx1_{i}") @ getattr(self, f"w1_{i}")
                             + getattr(self, f"wb1_{i}"))
            out = torch.relu(self._gather(mid, f"idx2_{i}") @ getattr(self, f"w2_{i}")
                             + getattr(self, f"wb2_{i}"))
            res = h[:, getattr(self, f"res_{i}"), :]
            if has_ds:
                res = res @ getattr(self, f"wd_{i}") + getattr(self, f"bd_{i}")
            h = torch.relu(out + res)
        return h[:, -1, :] @ self.head_w + self.head_b


class Workspace:
    """Intermediate tensors of `LastStepEnsemble.forward`, reused from call to call: one set
    per batch size, the two most recent sizes kept (a full chunk and a remainder). Not for
    two threads at once: keep one per thread."""

    KEEP = 2

    def __init__(self):
        self._sets = {}

    def tensors(self, n: int) -> "_TensorSet":
        got = self._sets.pop(n, None) or _TensorSet()
        self._sets[n] = got  # most recent last
        while len(self._sets) > self.KEEP:
            del self._sets[next(iter(self._sets))]
        return got


class _TensorSet:
    def __init__(self):
        self._held = {}

    def take(self, key, shape, dtype, ones_last: bool = False):
        """The tensor held under `key`, made anew when its shape or dtype changed or it was
        made on the other side of `torch.inference_mode` (an inference tensor cannot be
        written outside it). `ones_last`: its last column is 1 (set when made; the caller
        writes only the others)."""
        t = self._held.get(key)
        if t is None or t.shape != shape or t.dtype != dtype \
                or t.is_inference() != torch.is_inference_mode_enabled():
            t = self._held[key] = torch.empty(shape, dtype=dtype)
            if ones_last:
                t[..., -1] = 1.0
        return t


class LastStepEnsemble(nn.Module):
    """The `LastStepTcn` computation of K Tcns with one shared configuration, stacked.

    Each member's buffers get a leading K dimension and every layer runs as one batched
    gather + matmul over the members, so batch-1 latency stays close to a single member's
    (the same number of operations). `forward(x)` returns (K, N, n_classes) logits equal to
    each member's `Tcn.forward` to float rounding, for float32 input outside autograd (the
    planned path writes into preallocated tensors; `Classifier` prepares its input so).
    """

    def __init__(self, models):
        super().__init__()
        models = list(models)
        if not models:
            raise ValueError("LastStepEnsemble needs at least one model")
        fast = [m if isinstance(m, LastStepTcn) else LastStepTcn(m) for m in models]
        first = fast[0]
        base = {k: v for k, v in first.config.to_dict().items()
                if k not in ("channel_mean", "channel_std")}
        for i, f in enumerate(fast[1:], 1):
            other = {k: v for k, v in f.config.to_dict().items()
                     if k not in ("channel_mean", "channel_std")}
            if other != base or f.length != first.length:
                raise ValueError(f"ensemble member {i} has another TcnConfig than member 0: "
                                 f"{other} != {base}")
        self.config = first.config
        self.length = first.length
        self.members = len(fast)
        self.input_positions = first.input_positions
        self._layers = first._layers
        self._regular = dict(first._regular)
        for name, buf in first.named_buffers():
            if name.startswith(("idx", "res_")):
                self.register_buffer(name, buf.clone())
            else:
                stacked = torch.stack([dict(f.named_buffers())[name] for f in fast])
                if stacked.dim() == 2:  # biases, mean, std: (K, C) -> (K, 1, 1, C)
                    stacked = stacked[:, None, None, :]
                # weights stay (K, Cin, Cout): layers run as bmm on (K, N * Q, Cin)
                self.register_buffer(name, stacked.contiguous())
        self._plan = self._make_plan()

    def _make_plan(self):
        """The layers as fixed-shape steps when every gather is a strided view (T >= the
        receptive field, no causal padding) and the first block has a downsample: then the
        input normalisation folds into the first block's weights, the residual picks are
        slices, every intermediate lives in a reusable `Workspace`, and no matmul adds a bias
        (see `_deferred_biases`). None: the general path (`_forward_general`)."""
        if not self._layers or any(v is None for v in self._regular.values()) \
                or not self._layers[0][1]:
            return None
        c_in = self.config.in_channels
        p0 = self.input_positions[0]
        if self.input_positions != list(range(p0, self.length)):
            return None
        steps = []
        for i, has_ds in self._layers:
            res = getattr(self, f"res_{i}").tolist()
            step = res[1] - res[0] if len(res) > 1 else 1
            if step < 1 or res != list(range(res[0], res[0] + step * len(res), step)):
                return None
            steps.append(dict(i=i, ds=has_ds, q1=getattr(self, f"idx1_{i}").shape[0],
                              q2=getattr(self, f"idx2_{i}").shape[0], r=(res[0], step),
                              g1=self._regular[f"idx1_{i}"], g2=self._regular[f"idx2_{i}"]))
        kk = self.members
        if self.config.normalize:
            mean, std = self.input_mean.reshape(kk, c_in), self.input_std.reshape(kk, c_in)
            # Folded, the mean's term is computed from raw counts: its float32 rounding grows
            # with |mean| / std (1e-6 relative at the shipped 0.5, 3e-3 at 1e4): beyond 10,
            # normalise first (the general path).
            if float((mean.abs() / std).max()) > 10.0:
                return None
        else:
            mean = torch.zeros(kk, c_in, dtype=self.w1_0.dtype)
            std = torch.ones(kk, c_in, dtype=self.w1_0.dtype)
        for name, t in self._deferred_biases(steps, mean, std).items():
            self.register_buffer(name, t, persistent=False)
        return dict(p0=p0, steps=steps)

    def _deferred_biases(self, steps, mean, std) -> dict:
        """The planned path's weights. The convolutions' matmuls run without their bias, which
        would cost a broadcast copy of the bias into each output (a pass over it; no cheaper
        as a column of ones in their operand): a tensor y' = y - b is kept with its bias b
        deferred, and its consumer computes relu(y) = max(y', -b) + b while it gathers its
        taps (one clamp with a per-channel floor, which is also the ReLU's pass), the + b
        folded into the consumer's own bias: W relu(y) + c = W max(y', -b) + (c + W b). A
        downsample's small matmul adds the block's whole deferred bias through a column of
        ones in its operand, so a block's output is exact again (deferred through the whole
        net, the folded biases grew to ~100 against logits of ~10: float32 rounding 10x
        worse); after an identity residual it stays deferred, the head adds what is left.
        First block on the raw counts: W (x - m) / s + c = (W / s) x + (c - W m / s)."""
        kk, k = self.members, self.config.kernel_size
        out = {}

        def through(w, b, taps=1):  # W b, b (K, Cin) tiled per tap, w (K, taps * Cin, Cout)
            return torch.einsum("kc,kco->ko", b.repeat(1, taps), w)

        def floor(b, shape):  # -b on a gathered (K, ..., C) operand, C innermost
            return (-b).reshape(shape).contiguous()

        w1, w_ds = self.w1_0 / std.repeat(1, k)[:, :, None], self.wd_0 / std[:, :, None]
        b1 = self.wb1_0.reshape(kk, -1) - through(self.w1_0, mean / std, k)
        b_res = self.bd_0.reshape(kk, -1) - through(self.wd_0, mean / std)
        bias = None  # the block input's deferred bias (K, C); none for the raw counts
        for st in steps:
            i = st["i"]
            if i > 0:
                w1 = getattr(self, f"w1_{i}")
                b1 = getattr(self, f"wb1_{i}").reshape(kk, -1) + through(w1, bias, k)
                # taps (K, N, q1, k * Cin): the floor tiled per tap keeps its rows one run
                out[f"p_f1_{i}"] = floor(bias.repeat(1, k), (kk, 1, 1, -1))
                out[f"p_fr_{i}"] = floor(bias, (kk, 1, 1, -1))
                if st["ds"]:
                    w_ds = getattr(self, f"wd_{i}")
                    b_res = getattr(self, f"bd_{i}").reshape(kk, -1) + through(w_ds, bias)
                else:
                    b_res = bias
            out[f"p_w1_{i}"] = w1.contiguous()
            w2 = getattr(self, f"w2_{i}")
            b2 = getattr(self, f"wb2_{i}").reshape(kk, -1) + through(w2, b1, k)
            # conv2 taps (K, N, q2, k, Cmid): tiled over the taps too, or the clamp runs in
            # rows of Cmid floats (5x slower for the study's first block, measured)
            out[f"p_f2_{i}"] = floor(b1[:, None, :].expand(-1, k, -1), (kk, 1, 1, k, -1))
            out[f"p_fo_{i}"] = floor(b2, (kk, 1, -1))
            bias = b2 + b_res  # relu(conv2) + residual, both biases still to come
            if st["ds"]:  # (K, Cin + 1, Cout): the ones column adds them
                out[f"p_wd_{i}"] = torch.cat([w_ds, bias[:, None, :]], dim=1).contiguous()
                bias = torch.zeros_like(bias)
        out["p_fh"] = floor(bias, (kk, 1, -1))
        out["p_wh"] = self.head_w.transpose(1, 2).contiguous()  # (K, classes, C)
        out["p_bh"] = (self.head_b.reshape(kk, -1) + through(self.head_w, bias))[:, :, None]
        return out

    def _gather(self, x, name):
        # x (K, N, P, C) -> (K, N, Q, k * C); index P (past the end) is a zero row for causal
        # padding, appended only when some tap needs it (never for T >= receptive field).
        idx = getattr(self, name)
        k_, n, p, c = x.shape
        q, k = idx.shape
        view = _strided_taps(x, self._regular[name], q, k)  # the bmm's reshape copies it once
        if view is not None:
            return view
        flat = idx.reshape(-1)
        if idx.numel() and int(idx.max()) >= p:
            x = torch.cat([x, x.new_zeros(k_, n, 1, c)], dim=2)
        return torch.index_select(x, 2, flat).reshape(k_, n, q, k * c)

    def forward(self, x, workspace: "Workspace" = None):
        """(K, N, n_classes) logits of (N, T, C) input. `workspace`: intermediates to reuse
        across calls (one per thread); None allocates them."""
        if x.dim() != 3 or x.shape[1] != self.length or x.shape[2] != self.config.in_channels:
            raise ValueError(f"LastStepEnsemble input must be (N, {self.length}, "
                             f"{self.config.in_channels}), got {tuple(x.shape)}")
        if self._plan is None:
            return self._forward_general(x)
        return self._forward_planned(x, workspace or Workspace())

    def _forward_planned(self, x, ws: "Workspace"):
        # Every result goes into a workspace tensor: a 1024-series call otherwise allocates
        # and frees ~50 MB in MB-sized blocks, which glibc maps and unmaps (page faults: ~13k
        # per call measured, a fifth of its time). Matmul outputs carry deferred biases
        # (`_deferred_biases`): each clamp below applies the ReLU and the bias before it, and
        # each downsample's adds its block's.
        plan, kk = self._plan, self.members
        x = x.contiguous()
        n, t, c = x.shape
        k = self.config.kernel_size
        sn = t * c  # series stride of x
        base = x.storage_offset() + plan["p0"] * c
        held = ws.tensors(n)

        def buf(key, shape):
            return held.take(key, shape, x.dtype)

        def rows(h, q, width, offset, step):
            # (K, N, q, width) view of h (K, N, P, C): row j starts at position offset + j * step
            return h.as_strided((kk, n, q, width), (h.stride(0), h.stride(1), step * h.shape[3], 1),
                                h.storage_offset() + offset * h.shape[3])

        h = None  # (K, N, P, C) block output, bias deferred
        for st in plan["steps"]:
            i, q1, q2 = st["i"], st["q1"], st["q2"]
            w1, w2 = getattr(self, f"p_w1_{i}"), getattr(self, f"w2_{i}")
            c_mid, c_out = w1.shape[2], w2.shape[2]
            (s1, d1), (s2, d2), (r0, dr) = st["g1"], st["g2"], st["r"]
            if h is None:
                # Shared input: the taps of the raw counts, once for all members; the
                # broadcast matmul writes mid per member (a shared (N * q1, K * Cmid) product
                # would make the next gather a transpose, 5x slower).
                taps = buf(("t1", i), (n, q1, k * c))
                taps.copy_(x.as_strided((n, q1, k * c), (sn, d1 * c, 1), base + s1 * c))
                mid = buf(("m", i), (kk, n * q1, c_mid))
                torch.matmul(taps.view(n * q1, k * c), w1, out=mid)
            else:
                cin = h.shape[3]
                taps = buf(("t1", i), (kk, n, q1, k * cin))
                torch.clamp_min(rows(h, q1, k * cin, s1, d1), getattr(self, f"p_f1_{i}"),
                                out=taps)
                mid = buf(("m", i), (kk, n * q1, c_mid))
                torch.bmm(taps.view(kk, n * q1, k * cin), w1, out=mid)
            taps2 = buf(("t2", i), (kk, n, q2, k, c_mid))
            torch.clamp_min(mid.as_strided((kk, n, q2, k, c_mid),
                                           (n * q1 * c_mid, q1 * c_mid, d2 * c_mid, c_mid, 1),
                                           mid.storage_offset() + s2 * c_mid),
                            getattr(self, f"p_f2_{i}"), out=taps2)
            out = buf(("o", i), (kk, n * q2, c_out))
            torch.bmm(taps2.view(kk, n * q2, k * c_mid), w2, out=out)
            torch.clamp_min(out, getattr(self, f"p_fo_{i}"), out=out)
            # + the residual, its bias deferred with conv2's
            if h is None:
                r = held.take(("r", i), (kk, n, q2, c + 1), x.dtype, ones_last=True)
                r[..., :c].copy_(x.as_strided((n, q2, c), (sn, dr * c, 1), base + r0 * c))
                out.baddbmm_(r.view(kk, n * q2, c + 1), self.p_wd_0)
            elif st["ds"]:
                cin = h.shape[3]
                r = held.take(("r", i), (kk, n, q2, cin + 1), x.dtype, ones_last=True)
                torch.clamp_min(rows(h, q2, cin, r0, dr), getattr(self, f"p_fr_{i}"),
                                out=r[..., :cin])
                out.baddbmm_(r.view(kk, n * q2, cin + 1), getattr(self, f"p_wd_{i}"))
            else:
                r = buf(("r", i), (kk, n, q2, h.shape[3]))
                torch.clamp_min(rows(h, q2, h.shape[3], r0, dr), getattr(self, f"p_fr_{i}"),
                                out=r)
                out.view(kk, n, q2, c_out).add_(r)
            h = out.view(kk, n, q2, c_out)
        last = torch.clamp_min(h[:, :, -1, :], self.p_fh)
        # As (K, classes, N): MKL ran this small product 3x faster transposed (18 vs 53 us
        # for a chunk of 64 here). A new tensor: the caller keeps it.
        return torch.baddbmm(self.p_bh, self.p_wh, last.transpose(1, 2)).transpose(1, 2)

    def _forward_general(self, x):
        h = x[None, :, self.input_positions, :]
        if self.config.normalize:
            h = (h - self.input_mean) / self.input_std
        else:
            h = h.expand(self.members, -1, -1, -1)
        # Every intermediate below is a fresh tensor, so ReLU and the residual add run in place.
        for i, has_ds in self._layers:
            mid = torch.relu_(self._linear(self._gather(h, f"idx1_{i}"),
                                           getattr(self, f"w1_{i}"), getattr(self, f"wb1_{i}")))
            out = torch.relu_(self._linear(self._gather(mid, f"idx2_{i}"),
                                           getattr(self, f"w2_{i}"), getattr(self, f"wb2_{i}")))
            res = h[:, :, getattr(self, f"res_{i}"), :]
            if has_ds:
                res = self._linear(res, getattr(self, f"wd_{i}"), getattr(self, f"bd_{i}"))
            h = torch.relu_(out.add_(res))
        return self._linear(h[:, :, -1:, :], self.head_w, self.head_b)[:, :, 0, :]

    @staticmethod
    def _linear(x, w, b):
        # (K, N, Q, Cin) @ (K, Cin, Cout) + b as one baddbmm of (K, N * Q, Cin): a broadcast
        # matmul would expand the weights per series and run N * K tiny products; the bias
        # (K, 1, 1, Cout) rides in the same call.
        k_, n, q, c = x.shape
        return torch.baddbmm(b.reshape(k_, 1, -1), x.reshape(k_, n * q, c), w).reshape(
            k_, n, q, w.shape[2])

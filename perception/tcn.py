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
        if len(self.dilations) != len(self.channels) or any(int(d) < 1 for d in self.dilations):
            bad("dilations", "needs one positive dilation per block (as many as channels)")
        if self.kernel_size < 1:
            bad("kernel_size", "must be >= 1")
        if not 0.0 <= self.dropout < 1.0:
            bad("dropout", "must lie in [0, 1)")
        if self.n_classes < 2 or self.n_classes % 2 != 1:
            bad("n_classes", "must be an odd number >= 3 (statuses -n..n)")
        if self.in_channels < 1:
            bad("in_channels", "must be >= 1")
        if self.length < 1:
            bad("length", "must be >= 1")
        for field in ("channel_mean", "channel_std"):
            if len(getattr(self, field)) != self.in_channels:
                bad(field, f"needs {self.in_channels} values")
        if any(not s > 0 for s in self.channel_std):
            bad("channel_std", "values must be > 0")

    @property
    def n(self) -> int:
        return self.n_classes // 2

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
        path = Path(path)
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


def _causal_conv(c_in, c_out, kernel_size, dilation):
    padding = (kernel_size - 1) * dilation
    conv = nn.Conv1d(c_in, c_out, kernel_size, padding=padding, dilation=dilation)
    # The reference TCN's init, applied before weight norm so that g = ||v|| starts consistent.
    nn.init.normal_(conv.weight, 0.0, 0.01)
    conv = weight_norm(conv)
    layers = [conv]
    if padding > 0:
        layers.append(Chomp1d(padding))
    return layers


class TemporalBlock(nn.Module):
    def __init__(self, c_in, c_out, kernel_size, dilation, dropout):
        super().__init__()
        self.net = nn.Sequential(
            *_causal_conv(c_in, c_out, kernel_size, dilation), nn.ReLU(), nn.Dropout(dropout),
            *_causal_conv(c_out, c_out, kernel_size, dilation), nn.ReLU(), nn.Dropout(dropout),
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
    """(N, T, in_channels) -> (N, n_classes) logits from the last time step."""

    def __init__(self, config: TcnConfig = None):
        super().__init__()
        self.config = config or TcnConfig()
        cfg = self.config
        blocks = []
        c_in = cfg.in_channels
        for c_out, d in zip(cfg.channels, cfg.dilations, strict=True):
            blocks.append(TemporalBlock(c_in, int(c_out), cfg.kernel_size, int(d), cfg.dropout))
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
    """A separate eval-mode Tcn with the weight norm folded into plain weights (same outputs,
    no per-call norm recomputation). `copy.deepcopy` of a parametrized module shares state, so
    the copy is rebuilt from the state dict."""
    from torch.nn.utils import parametrize

    out = Tcn(TcnConfig.from_dict(model.config.to_dict()))
    out.load_state_dict(model.state_dict())
    for module in [m for m in out.modules() if parametrize.is_parametrized(m)]:
        parametrize.remove_parametrizations(module, "weight", leave_parametrized=True)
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

    def take(self, key, shape, dtype):
        """The tensor held under `key`, made anew when its shape or dtype changed or it was
        made on the other side of `torch.inference_mode` (an inference tensor cannot be
        written outside it)."""
        t = self._held.get(key)
        if t is None or t.shape != shape or t.dtype != dtype \
                or t.is_inference() != torch.is_inference_mode_enabled():
            t = self._held[key] = torch.empty(shape, dtype=dtype)
        return t


class LastStepEnsemble(nn.Module):
    """The `LastStepTcn` computation of K Tcns with one shared configuration, stacked.

    Each member's buffers get a leading K dimension and every layer runs as one batched
    gather + matmul over the members, so batch-1 latency stays close to a single member's
    (the same number of operations). `forward(x)` returns (K, N, n_classes) logits equal to
    each member's `Tcn.forward` to float rounding.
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
        input normalisation folds into the first block's weights, whose input all members
        share (one matmul of K * Cout columns instead of K of Cout), the residual picks are
        slices, and every intermediate can live in a reusable `Workspace`. None: the general
        path (`_forward_general`)."""
        if not self._layers or any(v is None for v in self._regular.values()) \
                or not self._layers[0][1]:
            return None
        k = self.config.kernel_size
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
        # First block on the raw counts: W (x - m) / s + b = (W / s) x + (b - W m / s), tiled
        # per tap; weights laid out (Cin_taps, K * Cout) for the shared input.
        kk = self.members
        if self.config.normalize:
            mean, std = self.input_mean.reshape(kk, c_in), self.input_std.reshape(kk, c_in)
            # Folded, the mean's term is computed from raw counts: its float32 rounding grows
            # with |mean| / std (1e-6 relative at the shipped 0.5, 3e-3 at 1e4): beyond 10,
            # normalise first (the general path).
            if float((mean.abs() / std).max()) > 10.0:
                return None
        else:
            mean, std = torch.zeros(kk, c_in), torch.ones(kk, c_in)

        def fold(w, b, taps):
            scale, shift = (1.0 / std).repeat(1, taps), (mean / std).repeat(1, taps)
            w_raw = w * scale[:, :, None]
            b_raw = b.reshape(kk, -1) - torch.einsum("kc,kco->ko", shift, w)
            return (w_raw.permute(1, 0, 2).reshape(w.shape[1], -1).contiguous(),
                    b_raw.reshape(-1).contiguous())

        for w_name, b_name, (w, b) in (("w1_raw", "wb1_raw", fold(self.w1_0, self.wb1_0, k)),
                                       ("wd_raw", "bd_raw", fold(self.wd_0, self.bd_0, 1))):
            self.register_buffer(w_name, w)
            self.register_buffer(b_name, b)
        return dict(p0=p0, steps=steps, c_in=c_in)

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
        # per call measured, a fifth of its time).
        plan, kk = self._plan, self.members
        x = x.contiguous()
        n, t, c = x.shape
        k = self.config.kernel_size
        sn = t * c  # series stride of x
        base = x.storage_offset() + plan["p0"] * c
        held = ws.tensors(n)

        def buf(key, shape):
            return held.take(key, shape, x.dtype)

        h = None  # (K, N, P, C) block input after the first block
        for st in plan["steps"]:
            i, q1, q2 = st["i"], st["q1"], st["q2"]
            w1, b1 = getattr(self, f"w1_{i}"), getattr(self, f"wb1_{i}")
            w2, b2 = getattr(self, f"w2_{i}"), getattr(self, f"wb2_{i}")
            c_mid = w1.shape[2]
            (s1, d1), (s2, d2), (r0, dr) = st["g1"], st["g2"], st["r"]
            if h is None:
                # Shared input: taps (N * q1, k * C) of the raw counts, one matmul for all
                # members; mid is laid out (N, q1, K, c_mid).
                taps = buf(("t1", i), (n, q1, k * c))
                taps.copy_(x.as_strided((n, q1, k * c), (sn, d1 * c, 1), base + s1 * c))
                mid = buf(("m", i), (n * q1, kk * c_mid))
                torch.addmm(self.wb1_raw, taps.view(n * q1, k * c), self.w1_raw, out=mid)
                mid_strides = (c_mid, q1 * kk * c_mid, d2 * kk * c_mid, kk * c_mid, 1)
                mid_offset = s2 * kk * c_mid
            else:
                cin = h.shape[3]
                p = h.shape[2]
                taps = buf(("t1", i), (kk, n, q1, k * cin))
                taps.copy_(h.as_strided((kk, n, q1, k * cin),
                                        (n * p * cin, p * cin, d1 * cin, 1),
                                        h.storage_offset() + s1 * cin))
                mid = buf(("m", i), (kk, n * q1, c_mid))
                torch.baddbmm(b1.reshape(kk, 1, -1), taps.view(kk, n * q1, k * cin), w1,
                              out=mid)
                mid_strides = (n * q1 * c_mid, q1 * c_mid, d2 * c_mid, c_mid, 1)
                mid_offset = s2 * c_mid
            torch.relu_(mid)
            # conv2 taps per member: (K, N, q2, k, c_mid), permuting the shared layout if any
            taps2 = buf(("t2", i), (kk, n, q2, k, c_mid))
            taps2.copy_(mid.as_strided((kk, n, q2, k, c_mid), mid_strides,
                                       mid.storage_offset() + mid_offset))
            c_out = w2.shape[2]
            out = buf(("o", i), (kk, n * q2, c_out))
            torch.baddbmm(b2.reshape(kk, 1, -1), taps2.view(kk, n * q2, k * c_mid), w2, out=out)
            torch.relu_(out)
            out4 = out.view(kk, n, q2, c_out)
            if h is None:
                r = buf(("r", i), (n, q2, c))
                r.copy_(x.as_strided((n, q2, c), (sn, dr * c, 1), base + r0 * c))
                res = buf(("d", i), (n * q2, kk * c_out))
                torch.addmm(self.bd_raw, r.view(n * q2, c), self.wd_raw, out=res)
                out4.add_(res.view(n, q2, kk, c_out).permute(2, 0, 1, 3))
            else:
                cin, p = h.shape[3], h.shape[2]
                picked = h.as_strided((kk, n, q2, cin), (n * p * cin, p * cin, dr * cin, 1),
                                      h.storage_offset() + r0 * cin)
                if st["ds"]:
                    r = buf(("r", i), (kk, n, q2, cin))
                    r.copy_(picked)
                    res = buf(("d", i), (kk, n * q2, c_out))
                    torch.baddbmm(getattr(self, f"bd_{i}").reshape(kk, 1, -1),
                                  r.view(kk, n * q2, cin), getattr(self, f"wd_{i}"), out=res)
                    out4.add_(res.view(kk, n, q2, c_out))
                else:
                    out4.add_(picked)
            h = torch.relu_(out4)
        last = h[:, :, -1, :]
        return torch.baddbmm(self.head_b.reshape(kk, 1, -1), last, self.head_w)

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

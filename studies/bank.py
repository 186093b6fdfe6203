"""The bank surrogate tier (`ffc-twin study --sensor bank:DIR`): no physics, real TCN.

Each stroke's tactile series is drawn from a *bank* — a folder in the published format (read
with `perception.data.load_folder`) of real or twin-generated series — and perceived by the
TCN, batched across all live episodes (`studies.batched.run_batched`).

Which series a stroke gets:
- if the folder has a `meta.csv` (or the dataset generator's `offsets.csv`) with columns
  `file,offset_mm`, one of the `k` series of the stroke's true region whose recorded offsets are
  nearest to the stroke's continuous offset, uniformly (`study.bank_neighbors`, default 5;
  k = 1 is strictly the nearest); a file of either name must be a regular file of at most
  `perception.data.MAX_OFFSETS_BYTES` (anything else there, a FIFO, a folder, is refused, not skipped);
- otherwise one series of the true region, uniformly.

What this assumes (say it in every report): strokes are **independent given the offset** (with
meta.csv) or **given the region** (without) — the stroke-to-stroke noise of one physical episode
(same cable, same socket wear, drift) is not modelled beyond the bank's own spread. Without
meta.csv the surrogate therefore makes exactly the memory module's independence assumption; with
it, the series near a region boundary are the ones a boundary offset gets, stroke after stroke,
which is how correlated perception errors enter.

Series that saw no contact (`perception.evaluate.no_contact_series`: zeroed counts that never
reach the scenario's `hardware.min_stroke_peak_counts`, 30 by default; 0 = off) are left out
of the draws, with a note naming how many and which (`no_contact_note`): the rig's driver and
the physics tier's perception refuse such a stroke (a fault, never perceived), and perceived,
rest noise reads as M, so a bank of them stopped falsely where the rig faults. Left out, not
refused: a bank `ffc-twin dataset generate` makes with the default surrogate holds a few such
M series (about 0.6 %, 3 of 500 at --seed 0) that a default-made bank must not be refused for.
A status left with no series at all (a region recorded with a dead sensor) is refused, naming
its files, their peaks and the threshold; one most of whose series saw no contact is said as a
warning (`dataset generate`'s rule for the same series).

Perception: the TCN is deterministic, so with `cache=True` (the default) the whole bank is
classified once, in fixed batches, before the first stroke — the same z in every worker whatever
the draw order; `cache=False` runs the TCN on every stroke's series, batched across the live
episodes (the same z up to float rounding of other batch shapes; slower; the benchmark reports
both).
"""

import csv
import hashlib
import os
import re
from pathlib import Path

import numpy as np

META_NAME = "meta.csv"
# The twin's dataset generator (`ffc-twin dataset`) writes `offsets.csv` (file,label,offset_mm,
# and `inserted` for its physics engine, after a `#` comment line; columns are taken by header
# name); either name is read, meta.csv first.
META_NAMES = (META_NAME, "offsets.csv")


class BankError(ValueError):
    """A bank folder that cannot serve the study (names file, line and value)."""


class BankNoContactWarning(UserWarning):
    """Most of a status's bank series saw no contact (left out of the draws: `Bank`)."""


def offsets_file(folder) -> Path | None:
    """The offsets file a bank reads (meta.csv first, else offsets.csv), None for neither.
    Whatever is there of that name counts (a FIFO, a folder: `_read_meta` refuses it; skipped,
    the bank drew per region without a word)."""
    return next((Path(folder) / n for n in META_NAMES if os.path.lexists(Path(folder) / n)),
                None)


def _read_meta(folder: Path):
    """{file name: offset_mm} from meta.csv / offsets.csv, or None when neither exists.
    BankError naming the file for one that is no regular file or over perception.data.MAX_OFFSETS_BYTES."""
    path = offsets_file(folder)
    if path is None:
        return None
    import io

    from perception.data import (
        MAX_OFFSETS_BYTES,
        DataError,
        parse_number,
        read_regular_file,
        short_text,
        undecodable_line,
    )

    try:
        raw = read_regular_file(path, MAX_OFFSETS_BYTES)
    except DataError as e:
        raise BankError(str(e)) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise BankError(f"{path}:{undecodable_line(e)}: not UTF-8 text ({e.reason})") from None
    # newline="": the lines as open(newline="") gave them (ends kept; csv reads each line)
    lines = io.StringIO(text, newline="").readlines()
    # Comment (`#`) and blank lines are skipped; errors still name the file's own line numbers.
    keep = [(i, ln) for i, ln in enumerate(lines, start=1)
            if ln.strip() and not ln.lstrip().startswith("#")]
    if not keep:
        raise BankError(f"{path}: empty (needs a header file,offset_mm and one row per series)")

    def cells_of(lineno, line):
        try:
            return [c.strip() for c in next(csv.reader([line]))]
        except csv.Error as e:  # (a field over csv's 128 kB limit: a traceback)
            raise BankError(f"{path}:{lineno}: not a CSV row ({e})") from None

    header = cells_of(*keep[0])
    if "file" not in header or "offset_mm" not in header:
        raise BankError(f"{path}:{keep[0][0]}: needs columns file,offset_mm, has {header}")
    i_file, i_off = header.index("file"), header.index("offset_mm")
    out = {}
    for lineno, line in keep[1:]:
        cells = cells_of(lineno, line)
        if len(cells) != len(header):
            raise BankError(f"{path}:{lineno}: {len(cells)} columns, header has {len(header)}")
        name, text = os.path.normpath(cells[i_file]), cells[i_off]  # (`./a.txt` is `a.txt`)
        try:
            # the series loader's number syntax: float() also takes "1_0" and full-width digits
            off = parse_number(text)
        except ValueError:
            raise BankError(f"{path}:{lineno}: offset_mm {short_text(text)} is not a "
                            "number") from None
        if not np.isfinite(off):
            raise BankError(f"{path}:{lineno}: offset_mm {short_text(text)} is not finite")
        if name in out:
            raise BankError(f"{path}:{lineno}: file {name!r} listed twice")
        out[name] = off
    return out


# The `*_version` fields of a dataset's stamp line (`twin.dataset.stamp_line`): what wrote the
# offsets, not what they hold.
_STAMP_VERSION = re.compile(rb", [a-z_]+_version [^,\r\n]*")


def _without_versions(head: bytes) -> bytes:
    """`head` (a file's first bytes) with the versions left out of its `# ffc-twin dataset:`
    stamp line, if it starts with one: a dataset regenerated byte for byte under another numpy
    was another bank, and its study refused to resume (stamps that name no versions, all
    before they did, hash as they always have)."""
    if not head.startswith(b"# ffc-twin dataset:"):
        return head
    end = head.find(b"\n")
    end = len(head) if end < 0 else end
    return _STAMP_VERSION.sub(b"", head[:end]) + head[end:]


def bank_fingerprint(folder) -> str:
    """SHA-256 over index.txt, meta.csv and every series file the index names, in its order
    (identity of a bank for `--resume`: a series edited or swapped since is a different bank;
    the versions in a dataset's stamp line are left out, `_without_versions`)."""
    folder = Path(folder)
    h = hashlib.sha256()
    for name in ("index.txt",) + META_NAMES:
        p = folder / name
        h.update(name.encode())
        if p.is_file():
            # (in pieces, the same hash: an offsets.csv beside the meta.csv the bank reads is
            # hashed too, unread and so uncapped, and a sparse 2 GB one was read whole)
            with open(p, "rb") as f:
                first = True
                while chunk := f.read(2**20):
                    if first:
                        chunk, first = _without_versions(chunk), False
                    h.update(chunk)
    index = folder / "index.txt"
    if index.is_file():
        for line in index.read_text(encoding="utf-8-sig", errors="replace").splitlines():
            fields = line.split()
            if not fields:
                continue
            p = folder / fields[0]
            h.update(b"\0" + fields[0].encode() + b"\0")
            h.update(hashlib.sha256(p.read_bytes()).digest() if p.is_file() else b"missing")
    return h.hexdigest()


def check_bank_folder(folder, n: int):
    """Cheap checks before any work: the folder and its index exist."""
    folder = Path(folder)
    if not folder.is_dir():
        from perception.data import path_note

        raise BankError(f"bank folder not found: {folder}{path_note(folder)}")
    if not (folder / "index.txt").is_file():
        raise BankError(f"bank folder {folder} has no index.txt (published format needed)")


class Bank:
    """Series of a bank folder grouped by region, with optional per-series offsets."""

    def __init__(self, folder, *, length: int, n: int, neighbors: int = 5, edges_mm=None,
                 width_mm=None, max_label_mismatch: float = 0.01,
                 min_peak_counts: float | None = None):
        """`min_peak_counts`: the scenario's hardware.min_stroke_peak_counts (None = its
        packaged default, 30; 0 = keep every series): series below it saw no contact and are
        left out of the draws (`no_contact`, `no_contact_note`); a status left with none is a
        BankError (see the module docstring)."""
        from perception.data import load_folder
        from perception.evaluate import no_contact_series

        folder = Path(folder)
        check_bank_folder(folder, n)
        if neighbors < 1:
            raise BankError(f"bank neighbors must be >= 1, got {neighbors}")
        data = load_folder(folder, length=length, n=n)
        if data.labels is None:
            raise BankError(f"bank folder {folder} is unlabelled; a bank needs labels")
        if min_peak_counts is None:
            from twin.hardware_config import HardwareConfig

            min_peak_counts = HardwareConfig().min_stroke_peak_counts
        self.min_peak_counts = float(min_peak_counts)
        # (file as index.txt names it, label, peak |counts|) of each series left out
        self.no_contact = []
        dead = no_contact_series(data, self.min_peak_counts)
        if dead:
            names = [os.path.normpath(os.path.relpath(data.files[i], folder)) for i, _ in dead]
            self.no_contact = [(f, int(data.labels[i]), peak)
                               for f, (i, peak) in zip(names, dead, strict=True)]
            self._refuse_statuses_without_contact(folder, data.labels, n)
            gone = {i for i, _ in dead}
            data = data.subset([i for i in range(len(data)) if i not in gone])
        self.folder = folder
        self.n = n
        self.neighbors = int(neighbors)
        self.series = np.ascontiguousarray(data.series, dtype=np.float32)
        self.labels = np.asarray(data.labels, dtype=np.int64)
        # (samples of each series before the T cut: held to the model's training strokes)
        self.lengths = np.asarray(data.lengths, dtype=np.int64)
        # As index.txt names them (a sub-folder kept: `sub/a.txt` and `sub2/a.txt` are two
        # series), the names meta.csv / offsets.csv give the offsets by.
        self.files = [os.path.normpath(os.path.relpath(f, folder)) for f in data.files]
        self.hashes = list(data.hashes)  # content hashes, to match a model's split.json
        # Recording session of each series (file-name date, else the folder): a model trained
        # with session transitions perceives each in its own session's labels, the labels the
        # bank's index gives it.
        self.sessions = data.sessions()
        meta = _read_meta(folder)
        self.meta_path = offsets_file(folder)
        self.has_offsets = meta is not None
        if meta is not None:
            missing = [f for f in self.files if f not in meta]
            if missing:
                raise BankError(f"{self.meta_path}: no offset_mm for {len(missing)} "
                                f"series, e.g. {missing[0]!r}")
            self.offsets = np.array([meta[f] for f in self.files], float)
            if edges_mm is not None and width_mm is not None:
                self._check_labels(edges_mm, width_mm, max_label_mismatch)
        else:
            self.offsets = None
        # Per status: bank indices (sorted by offset when offsets are known).
        self.by_status = {}
        for s in range(-n, n + 1):
            idx = np.flatnonzero(self.labels == s)
            if idx.size == 0:
                raise BankError(f"bank {folder} has no series of status {s} (label {s}); "
                                f"every region -{n}..{n} is needed")
            if self.offsets is not None:
                idx = idx[np.argsort(self.offsets[idx], kind="stable")]
            self.by_status[s] = idx
        self._z = np.full(len(self.labels), -99, dtype=np.int64)  # cached perceptions

    def _refuse_statuses_without_contact(self, folder, labels, n):
        """BankError for a status every series of which saw no contact (`self.no_contact`):
        left out, it would have none to draw, and the study would be refused as having no
        series of it, without the reason."""
        from perception.evaluate import no_contact_tally, no_contact_text, status_names

        names = dict(zip(range(-n, n + 1), status_names(n), strict=True))
        tally, _ = no_contact_tally([label for _, label, _ in self.no_contact], labels, n)
        for s, (count, total) in tally.items():
            if total and count == total:
                dead = [(f, p) for f, label, p in self.no_contact if label == s]
                raise BankError(
                    f"bank {folder}: every series of status {s} ({names[s]}), "
                    f"{total} of {total}, saw no contact: "
                    + no_contact_text([f for f, _ in dead], [p for _, p in dead],
                                      self.min_peak_counts)
                    + ". Rest noise, perceived, reads as M (false stops where the rig faults): "
                    "record that region again with the sensor plugged in and the pad on the "
                    "FFC, or, if the counts are right for this sensor, lower the scenario's "
                    "hardware.min_stroke_peak_counts (0 turns the check off)")

    def no_contact_note(self) -> tuple[str, bool] | None:
        """(note, is_warning) on the series left out for no contact (`self.no_contact`), None
        for none: a warning where most of a status's series are (what is left of it is a
        thin sample; `dataset generate` warns of such a region too), else a note."""
        if not self.no_contact:
            return None
        from perception.evaluate import no_contact_tally, no_contact_text, tally_text

        dead = [label for _, label, _ in self.no_contact]
        # (every series' label: those drawn from and those left out)
        tally, most = no_contact_tally(dead, [*self.labels, *dead], self.n)
        count = len(self.no_contact)
        text = (f"bank: {count} of its {count + len(self)} series ("
                + tally_text(tally, [s for s in tally if tally[s][0]], self.n)
                + ") saw no contact, left out of the draws: "
                + no_contact_text([f for f, _, _ in self.no_contact],
                                  [p for _, _, p in self.no_contact], self.min_peak_counts)
                + "; perceived, rest noise reads as M")
        return text, bool(most)

    def _check_labels(self, edges_mm, width_mm, max_fraction):
        """The bank's labels must be the scenario's regions of its offsets (same P_L, P_R, δ)."""
        from twin.regions import status_of_offset

        expect = np.atleast_1d(status_of_offset(self.offsets, edges_mm, width_mm, self.n))
        bad = np.flatnonzero(expect != self.labels)
        if bad.size > max_fraction * len(self.labels):
            k = bad[0]
            raise BankError(
                f"{self.meta_path}: {bad.size} of {len(self.labels)} series are labelled "
                f"differently from the scenario's regions (edges_mm {list(edges_mm)}, width_mm "
                f"{width_mm:g}), e.g. {self.files[k]} at {self.offsets[k]:+.3f} mm has label "
                f"{self.labels[k]} but status {expect[k]}: run the study with the regions the "
                f"bank was generated with")

    def __len__(self):
        return len(self.labels)

    def draw(self, status, offset_mm, rng) -> np.ndarray:
        """Bank indices for strokes of the given true statuses and offsets (vectorised)."""
        status = np.asarray(status, dtype=np.int64)
        offset_mm = np.asarray(offset_mm, dtype=float)
        out = np.empty(status.size, dtype=np.int64)
        r = rng.random(status.size)
        for s in np.unique(status):
            sel = np.flatnonzero(status == s)
            pool = self.by_status[int(s)]
            if self.offsets is None:
                out[sel] = pool[np.minimum((r[sel] * pool.size).astype(np.int64),
                                           pool.size - 1)]
                continue
            k = min(self.neighbors, pool.size)
            offs = self.offsets[pool]
            pos = np.searchsorted(offs, offset_mm[sel])
            # The k nearest lie within [pos - k, pos + k): pick them by distance.
            win = pos[:, None] + np.arange(-k, k)[None, :]
            valid = (win >= 0) & (win < pool.size)
            winc = np.clip(win, 0, pool.size - 1)
            dist = np.where(valid, np.abs(offs[winc] - offset_mm[sel][:, None]), np.inf)
            # Stable tie-break by window position keeps the draw deterministic.
            nearest = np.argsort(dist, axis=1, kind="stable")[:, :k]
            pick = np.minimum((r[sel] * k).astype(np.int64), k - 1)
            out[sel] = pool[winc[np.arange(sel.size), nearest[np.arange(sel.size), pick]]]
        return out


class BankPerceiver:
    """`perceive(status, offset, rng)` for run_batched: bank draw + batched TCN."""

    def __init__(self, bank: Bank, classifier, *, cache: bool = True, batch: int = 4096):
        self.bank = bank
        self.classifier = classifier
        self.cache = cache
        self.batch = batch
        self.series_classified = 0  # series the TCN actually ran on (for the benchmark)

    def _predict(self, idx):
        """z of the bank series `idx`, each read in its recording session's labels."""
        zs = []
        for a in range(0, len(idx), self.batch):
            sel = idx[a:a + self.batch]
            from perception.model import predict_loaded

            # (the loader read the bank: its warnings named the files already)
            z, _ = predict_loaded(self.classifier, self.bank.series[sel],
                                  [self.bank.sessions[i] for i in sel])
            zs.append(np.asarray(z, dtype=np.int64))
        self.series_classified += len(idx)
        return np.concatenate(zs) if zs else np.zeros(0, np.int64)

    def classify_all(self):
        """Classify every bank series once, in fixed batches (same z in every worker)."""
        if np.any(self.bank._z == -99):
            self.bank._z[:] = self._predict(np.arange(len(self.bank)))
        return self.bank._z

    def __call__(self, status, offset_mm, rng):
        idx = self.bank.draw(status, offset_mm, rng)
        if not self.cache:
            return self._predict(idx)
        return self.classify_all()[idx]

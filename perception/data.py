"""Loading and writing tactile series in the published format.

Format (see ``shared/data/published/README.md``): a folder holds one series per file plus an
``index.txt`` whose lines read ``<file name> <label>``; a series file holds one sample per line,
three whitespace-separated numbers ``x y z`` (sensor counts after zeroing).

Policy (what the loaders accept, repair or reject):

- Line endings CRLF, LF or CR, a last line without newline, a UTF-8 BOM, and blank lines are
  accepted everywhere; in ``index.txt`` lines starting with ``#`` are comments.
- A sample with a ``NaN`` (or ``inf``, or a number beyond float32's range, ~3.4e38, which the
  model could only read as inf) value is *bad*. Bad values are repaired by linear
  interpolation per channel from that channel's neighbouring good values (the nearest good value
  at either end) and counted; one warning per file names the file and the lines repaired. A series
  with more than ``max_bad_fraction`` (10 %) bad samples raises :class:`DataError` naming the
  file and the first bad line.
- A line of only ``NaN`` tokens but fewer than 3 (``NaN NaN``: a dropped reading) is a bad
  sample like ``NaN NaN NaN``, repaired and counted as above.
- Any other line without exactly 3 columns, a token that is not a number, a series shorter than
  ``min_length`` samples (default T/2) or longer than ``max_length`` (default 2T), a missing or
  unreadable file, a missing ``index.txt``, a duplicate file name in the index and a label that
  is not an integer in ``-n..n`` raise :class:`DataError` naming the file and the line (a line
  or token quoted in the message is cut short).
- Every file the loaders read (series, ``index.txt``) must be a regular file (a FIFO would
  block the read for ever, a device never end) of at most ``MAX_SERIES_BYTES`` (4 MiB; the
  published series are ~1 kB) or ``MAX_INDEX_BYTES`` (64 MiB): checked before it is opened,
  else a :class:`DataError` naming the file (an empty sparse 300 MB file once took 5.6 GB).
- A name ``index.txt`` lists is a name inside the folder: no absolute name, no ``..``, no NUL
  byte; one the system refuses (over 255 bytes) is a :class:`DataError` naming the index line,
  and a name holding a character that prints as nothing (a U+FEFF past the file's start, of a
  second index joined on) is shown escaped in the messages, not read past. A
  symlink the folder holds is followed wherever it leads (a folder of symlinks into the
  published recordings selects a subset without copying it), for labelled and unlabelled
  folders alike: the user put it there and the loader reads with the user's own permissions
  (a line or token quoted in an error is cut short). The folder itself may be a symlink.
- A labelled folder's series come in its ``index.txt`` order; an unlabelled folder's (every
  ``*.txt`` but ``index.txt``) in file-name order (sorted code points: ``s10`` before ``s2``),
  whatever order the file system lists them in.
- A labelled folder whose ``index.txt`` is gone or replaced by the time its last series file
  is read (``dataset generate --force`` rewriting it: the new series under the old labels)
  raises :class:`DataError` naming the folder.
- A series with a sample beyond ``PLAUSIBLE_COUNTS`` (10,000 counts; the recordings peak at
  607) loads with a :class:`RangeWarning` naming the file: it is no sensor reading.
- Every series gets a fixed length ``T`` (default 66, the study's minimum length): a longer one
  is truncated to its first ``T`` samples (up to ``max_length``: of a series longer than 2T the
  model would read under half, e.g. the pre-contact rest of a stroke sampled at 90 Hz, and
  read it as whatever that resembles); a shorter one is padded by repeating its last sample
  and flagged in ``Dataset.padded``. The next ``TAIL_SAMPLES`` samples after the first ``T``
  are kept beside them (``Dataset.tail``, padded the same way) for training's time-shift
  augmentation: a recording that started later shows the stroke's own later samples.
- Identical series (same values after parsing, whatever the line endings) are kept once when
  several folders are loaded together (:func:`load_folders`): the published ``offset_sweep`` holds
  33 copies of ``train_valid_set`` files, which must never land on both sides of a split. A
  duplicate with a different label raises :class:`DataError` naming both files.
- A series' *recording session* (:func:`session_of`) is the date prefix of the published file
  names (``240623-105.txt`` -> ``240623``), otherwise the folder it is in; leave-one-session-out
  folds (:func:`session_folds`) measure how perception carries over to a session it never saw.
- Optional per-channel normalisation ``(x - mean) / std`` is off by default (the study used raw
  counts); the statistics come from the training set and are saved with the model.
"""

import dataclasses as dc
import hashlib
import itertools
import math
import os
import re
import stat
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

INDEX_NAME = "index.txt"
DEFAULT_LENGTH = 66
DEFAULT_N = 3
MAX_BAD_FRACTION = 0.10
# Samples kept after the first T (`Dataset.tail`) for a training time shift of up to this many
# samples: the recordings run 58-75 samples and end at the stroke's peak force, so a later start
# shows the series' own later samples as far as it has them (at T = 66 up to 9, median 2 in the
# published sets), then its last sample held, as the length policy pads.
TAIL_SAMPLES = 16
# First line of the `offsets.csv` that `ffc-twin dataset generate` writes beside a twin
# dataset (not part of the published format): how a folder of twin series is told apart.
TWIN_DATASET_STAMP = "# ffc-twin dataset"
# Bytes a file the loaders read may hold, checked before it is read (`read_regular_file`): a
# published series is ~1 kB (58-75 lines of ~15 bytes) and a series at the ceiling of the
# longest T (2 * 1024 samples) ~60 kB, so 4 MiB is no recording; the published index.txt is
# 6 kB, and 64 MiB lists some two million series. (An empty sparse 300 MB series file listed
# in index.txt took 5.6 GB to read and ended in a 1.26 GB error line.)
MAX_SERIES_BYTES = 4 * 2**20
MAX_INDEX_BYTES = 64 * 2**20
# Bytes an offsets file (meta.csv, a twin dataset's offsets.csv) may hold, checked before it is
# read (`perception.data.read_regular_file`): a line per series of ~35 bytes
# (`twin-2099999.txt,-10,-12.345678,1`), and the largest dataset `dataset generate` writes,
# 21 regions x 100,000 series (regions.n <= 10, twin.cmd_dataset.MAX_PER_REGION), is ~74 MB.
# A sparse 2 GB offsets.csv took 15 GB to read and ended in a csv traceback; a FIFO of that
# name was taken for no offsets file at all (the study drew per region, in silence).
# The readers of offsets.csv (studies.bank, perception.train, twin.dataset) take this cap.
MAX_OFFSETS_BYTES = 128 * 2**20


def is_twin_dataset(folder) -> bool:
    """True for a folder `ffc-twin dataset generate` wrote (its offsets.csv's first line; a
    UTF-8 BOM before it, as an editor writes one, is read past)."""
    path = Path(folder) / "offsets.csv"
    try:
        # (a FIFO of that name would block the open for ever; dataset generate writes a file)
        if regular_file_stat(path) is None:
            return False
        # (utf-8-sig: a BOM hid the stamp, and a twin dataset passed for recordings where the
        # loaders refuse one, `calibrate fit --data`, `perception train --data`)
        with open(path, encoding="utf-8-sig", errors="replace") as f:
            # (at most the stamp's length: a first line of 300 MB is no stamp either)
            return f.readline(len(TWIN_DATASET_STAMP)).startswith(TWIN_DATASET_STAMP)
    except (OSError, ValueError):  # (ValueError: FileProblem, or a NUL in the path)
        return False
# The published recordings peak at 607 counts (unlabeled/240306-37) and the twin's strokes stay
# under 800: a sample beyond this is a unit mix-up or a garbled stream, not a reading (the
# network extrapolates and its answer means nothing), so loading such a file warns.
PLAUSIBLE_COUNTS = 1e4


class DataError(ValueError):
    """A tactile file that cannot be used; the message names the file (and line)."""


class RepairWarning(UserWarning):
    """Bad (NaN) samples were repaired by interpolation."""


class RangeWarning(UserWarning):
    """A series holds samples far beyond any sensor reading (`PLAUSIBLE_COUNTS`)."""


@dc.dataclass
class SeriesFile:
    """One parsed series file: values after repair, and what the repair did."""

    path: str
    values: np.ndarray  # (L, 3) float64, finite
    repaired_lines: list[int]  # 1-based line numbers of the repaired samples
    repaired_index: list[int] = dc.field(default_factory=list)  # their sample indices (0-based)

    @property
    def repaired(self) -> int:
        return len(self.repaired_lines)


@dc.dataclass
class Dataset:
    """A labelled (or unlabelled) set of fixed-length series."""

    series: np.ndarray  # (N, T, 3) float32, raw counts unless normalised
    labels: np.ndarray | None  # (N,) int64 in -n..n; None for an unlabelled folder
    files: list[str]  # path of each series file
    lengths: np.ndarray  # (N,) int, samples in the file before truncation/padding
    padded: np.ndarray  # (N,) bool, shorter than T and padded with the last sample
    repaired_nan: int = 0  # samples repaired by interpolation over all kept series
    duplicates: list[list[str]] = dc.field(default_factory=list)  # [dropped, kept] pairs
    hashes: list[str] = dc.field(default_factory=list)  # content hash of each series
    n: int = DEFAULT_N
    repaired: np.ndarray = None  # (N,) int, repaired samples per series (zeros if not given)
    # (N, K, 3): samples T..T+K-1 of each series (the length policy's padding past its end),
    # normalised like `series`; K = 0 when not given (a time shift then holds the last sample).
    tail: np.ndarray = None

    def __post_init__(self):
        if self.repaired is None:
            self.repaired = np.zeros(len(self.series), dtype=np.int64)
        if self.tail is None:
            self.tail = np.zeros((len(self.series), 0, self.series.shape[2]), dtype=np.float32)

    def __len__(self) -> int:
        return int(self.series.shape[0])

    @property
    def length(self) -> int:
        return int(self.series.shape[1])

    def subset(self, index) -> "Dataset":
        index = np.asarray(index, dtype=np.int64)
        kept = {self.files[i] for i in index}
        return Dataset(
            series=self.series[index],
            labels=None if self.labels is None else self.labels[index],
            files=[self.files[i] for i in index],
            lengths=self.lengths[index],
            padded=self.padded[index],
            repaired_nan=int(self.repaired[index].sum()),
            # only the copies of series this subset holds (a report counts them beside it)
            duplicates=[pair for pair in self.duplicates if pair[1] in kept],
            hashes=[self.hashes[i] for i in index] if self.hashes else [],
            n=self.n,
            repaired=self.repaired[index],
            tail=self.tail[index],
        )

    def sessions(self) -> list[str]:
        """Recording session of each series (:func:`session_of` of its file)."""
        return [session_of(f) for f in self.files]

    def class_counts(self) -> np.ndarray:
        if self.labels is None:
            raise DataError("dataset has no labels")
        return np.bincount(self.labels + self.n, minlength=2 * self.n + 1)


def undecodable_line(e: UnicodeDecodeError) -> int:
    """The line (1-based; ends \\r\\n, \\r or \\n, as `_read_lines` splits) holding the byte a
    UTF-8 decode refused: a CR-only file's bad byte on line 5 is not line 1."""
    head = e.object[: e.start].replace(b"\r\n", b"\n")  # e.start counts after a BOM
    return head.count(b"\n") + head.count(b"\r") + 1


def short_text(value) -> str:
    """`reliability.filter.short_repr` of text read from a file, for a message (a line of 1.26
    GB of NULs was once echoed whole)."""
    from reliability.filter import short_repr  # (imported here: it loads scipy)

    return short_repr(value)


def file_kind(mode: int) -> str:
    """What a file that is not a regular one is, from its st_mode, for a message."""
    kinds = [(stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"),
             (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
             (stat.S_ISSOCK, "a socket")]
    return next((name for test, name in kinds if test(mode)), "not a plain file")


class FileProblem(ValueError):
    """Why `regular_file_stat` refuses a path, for its caller's own message: `text`, what the
    system says of a path it cannot follow ("Too many levels of symbolic links", `mode` None)
    or "not a regular file (a FIFO)" (`mode`, the st_mode of the file that is there)."""

    def __init__(self, text: str, mode: int | None = None):
        super().__init__(text)
        self.text, self.mode = text, mode

    @property
    def is_folder(self) -> bool:
        return self.mode is not None and stat.S_ISDIR(self.mode)

    def message(self, subject, advice: str = "", reading: str = "cannot read it") -> str:
        """'<subject>: <reading>: <text>' for a path the system cannot follow, '<subject>:
        <text>: <advice>' for a file of another kind: the wording the callers share."""
        if self.mode is None:
            return f"{subject}: {reading}: {self.text}"
        return f"{subject}: {self.text}" + (f": {advice}" if advice else "")


def regular_file_stat(path, missing=(FileNotFoundError,)) -> os.stat_result | None:
    """os.stat of `path`, a regular file (symlinks followed), before anything opens it (a FIFO
    blocks the open for ever): None where nothing is there (a dangling symlink too; `missing`:
    the OSErrors that mean so), FileProblem for another kind of file or a path the system
    cannot follow (a symlink loop, a name over 255 bytes, a folder on the way unreadable). A
    NUL in the path: os.stat's own ValueError ("embedded null byte"), for the caller to word."""
    try:
        st = os.stat(path)
    except missing:
        return None
    except OSError as e:
        raise FileProblem(e.strerror or str(e)) from None
    if not stat.S_ISREG(st.st_mode):
        raise FileProblem(f"not a regular file ({file_kind(st.st_mode)})", mode=st.st_mode)
    return st


def _size_text(size: int) -> str:
    return f"{size} bytes" if size < 2**20 else f"{size} bytes ({size / 2**20:.1f} MiB)"


# (what each cap is for, in its message)
_CAP_NOTES = {MAX_SERIES_BYTES: "a series file (MAX_SERIES_BYTES; a published one is ~1 kB)",
              MAX_INDEX_BYTES: "an index.txt (MAX_INDEX_BYTES; the published one is 6 kB)",
              MAX_OFFSETS_BYTES: "an offsets file (MAX_OFFSETS_BYTES; ~35 bytes a series)"}


def read_regular_file(path, max_bytes: int = MAX_SERIES_BYTES) -> bytes:
    """The bytes of `path`, a regular file (symlinks followed) of at most `max_bytes`, both
    checked before it is opened: a FIFO blocks a read for ever, a device or a sparse file of
    GBs fills the memory. DataError naming the file and its size otherwise."""
    path = Path(path)
    try:
        st = regular_file_stat(path)
    except FileProblem as e:  # ("cannot read:", as the read's own error below says it)
        raise DataError(e.message(path, reading="cannot read")) from None
    if st is None:
        raise DataError(f"{path}: file not found") from None

    def too_big(size):
        what = _CAP_NOTES.get(max_bytes, "this file")
        return DataError(f"{path}: {_size_text(size)}, over the {_size_text(max_bytes)} cap "
                         f"for {what}: no tactile data")

    if st.st_size > max_bytes:
        raise too_big(st.st_size)
    try:
        with open(path, "rb") as f:
            raw = f.read(max_bytes + 1)  # (one more: a file that grew since the stat)
    except OSError as e:
        raise DataError(f"{path}: cannot read: {e.strerror or e}") from None
    if len(raw) > max_bytes:
        raise too_big(len(raw))
    return raw


def _read_lines(path: Path, max_bytes: int = MAX_SERIES_BYTES) -> list[str]:
    raw = read_regular_file(path, max_bytes)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise DataError(f"{path}:{undecodable_line(e)}: not UTF-8 text") from None
    return split_lines(text)


def split_lines(text: str) -> list[str]:
    r"""`text`'s lines, ended at \r\n, \r or \n (and a last one may have none): the one rule of
    every line-numbered reader (series, index, counts CSV). str.splitlines would also break at
    a form feed, \x1c-\x1e, \x85 or U+2028, and every line number after it would be off."""
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    return lines


# A number as the sensor writes it: ASCII digits, an optional exponent, or NaN/inf (which the
# NaN policy handles). Python's float() alone also takes "1_000" and non-ASCII digits, which
# no sensor sends: such a token is a garbled line, not a value.
_INTEGER = re.compile(r"[+-]?[0-9]+")
# (`[0-9]+(?:\.[0-9]*)?`, not `[0-9]+\.?[0-9]*`: the same numbers, but the latter splits a run
# of digits in every way before it refuses a bad end, quadratic: a 30,000-digit token took 20 s,
# a line of the 4 MiB a series file may hold days)
_NUMBER = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"
                     r"|[+-]?(?:nan|inf|infinity)", re.IGNORECASE)


_NAN_TOKEN = re.compile(r"[+-]?nan", re.IGNORECASE)


def parse_number(token: str) -> float:
    """float(token) for a plain decimal number (or NaN/inf); ValueError otherwise."""
    if not _NUMBER.fullmatch(token):
        raise ValueError(f"not a number: {token!r}")
    return float(token)


def _parse_value(token: str, path: Path, lineno: int) -> float:
    try:
        return parse_number(token)
    except ValueError:
        raise DataError(f"{path}:{lineno}: not a number: {short_text(token)}") from None


FLOAT32_MAX = float(np.finfo(np.float32).max)


def beyond_float32_as_inf(values: np.ndarray) -> np.ndarray:
    """float64 `values` with every number beyond float32 (the model's input) set to inf: as
    unusable as an inf sample, and counted as one."""
    values = np.asarray(values, dtype=np.float64)
    if (np.abs(values[np.isfinite(values)]) > FLOAT32_MAX).any():
        values = np.where(np.abs(values) > FLOAT32_MAX, np.inf, values)
    return values


def repaired_in_memory(values: np.ndarray, where: str,
                       max_bad_fraction: float = MAX_BAD_FRACTION,
                       detail: str = "", warn: bool = False,
                       window: int | None = None) -> np.ndarray:
    """An (L, C) series with the module's NaN policy applied: isolated NaN/inf samples
    repaired (counted in a `RepairWarning` naming `where` when `warn`), more than
    `max_bad_fraction` of them (or an unrepairable channel) a DataError (a ValueError) naming
    `where` (a series index, a stroke, file:line) plus `detail`. With `window` (the model's
    T), the limit also holds for the first `window` samples of a longer series, the ones the
    model reads (as the file loader's)."""
    values = beyond_float32_as_inf(values)
    finite = np.isfinite(values).all(axis=1)
    if window is not None and len(values) > window:
        in_window = int((~finite[:window]).sum())
        if in_window > max_bad_fraction * window:
            raise DataError(f"{where}: {in_window} of the first {window} samples (the ones the "
                            f"model reads) are NaN/inf (more than {max_bad_fraction:.0%})")
    bad = int((~finite).sum())
    if not bad:
        return values
    if bad > max_bad_fraction * values.shape[0]:
        raise DataError(f"{where}: {bad} of {values.shape[0]} samples are NaN/inf (more than "
                        f"{max_bad_fraction:.0%}){detail}")
    try:
        repaired = repair_bad_samples(values)
    except ValueError as e:
        raise DataError(f"{where}: cannot repair NaN samples: {e}") from None
    if warn:
        warnings.warn(f"{where}: repaired {bad} NaN/inf sample(s) of {values.shape[0]} by "
                      "interpolation", RepairWarning, stacklevel=3)
    return repaired


def repair_bad_samples(values: np.ndarray) -> np.ndarray:
    """Replace non-finite values by linear interpolation per channel (nearest at the ends).

    `values` is (L, C); a channel with no finite value cannot be repaired (ValueError).
    """
    out = np.array(values, dtype=np.float64, copy=True)
    t = np.arange(out.shape[0])
    for c in range(out.shape[1]):
        good = np.isfinite(out[:, c])
        if good.all():
            continue
        if not good.any():
            raise ValueError(f"channel {c} has no finite value to interpolate from")
        out[~good, c] = np.interp(t[~good], t[good], out[good, c])
    return out


def read_series_file(path, *, max_bad_fraction: float = MAX_BAD_FRACTION,
                     min_length: int = 1, min_length_why: str = "",
                     max_length: int | None = None, max_length_why: str = "") -> SeriesFile:
    """Parse one `x y z` series file, repairing isolated NaN samples (see the module policy).
    `min_length_why`: where `min_length` comes from, for the too-short message; `max_length`
    (None: no ceiling) and `max_length_why` likewise for the too-long one."""
    path = Path(path)
    rows = []
    linenos = []
    for lineno, line in enumerate(_read_lines(path), start=1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 3:
            if len(tokens) < 3 and all(_NAN_TOKEN.fullmatch(tok) for tok in tokens):
                # A dropped reading written with fewer NaN tokens (the published README calls
                # its glitch a `NaN NaN` sample; the published line itself has three tokens):
                # no value survives, so it is a bad sample, repaired and counted like
                # `NaN NaN NaN` rather than ending a whole evaluation on a column count.
                rows.append([math.nan] * 3)
                linenos.append(lineno)
                continue
            raise DataError(f"{path}:{lineno}: expected 3 columns `x y z`, got {len(tokens)}: "
                            f"{short_text(line.strip())}")
        rows.append([_parse_value(tok, path, lineno) for tok in tokens])
        linenos.append(lineno)
    if len(rows) < max(1, min_length):
        why = f" ({min_length_why})" if min_length_why else ""
        raise DataError(f"{path}: {len(rows)} samples, need at least {max(1, min_length)}{why}")
    if max_length is not None and len(rows) > max_length:
        why = f" ({max_length_why})" if max_length_why else ""
        raise DataError(f"{path}: {len(rows)} samples, at most {max_length} accepted{why}")
    values = beyond_float32_as_inf(np.asarray(rows, dtype=np.float64))
    bad = ~np.isfinite(values).all(axis=1)
    bad_index = np.flatnonzero(bad).tolist()
    bad_lines = [linenos[i] for i in bad_index]
    if bad_lines:
        values = repaired_in_memory(values, f"{path}:{bad_lines[0]}", max_bad_fraction,
                                    detail=f"; lines {_line_list(bad_lines)}")
    return SeriesFile(path=str(path), values=values, repaired_lines=bad_lines,
                      repaired_index=bad_index)


def _line_list(lines: Sequence[int], limit: int = 10) -> str:
    shown = ", ".join(str(x) for x in lines[:limit])
    return shown + (", ..." if len(lines) > limit else "")


def warn_repaired(sf: SeriesFile, stacklevel: int = 2) -> None:
    """The policy's one warning per file (a RepairWarning naming the file and the lines
    repaired), where `sf` had bad samples; `stacklevel` as warnings.warn's, from the caller."""
    if sf.repaired:
        warnings.warn(f"{sf.path}: repaired {sf.repaired} NaN/inf sample(s) by interpolation "
                      f"(lines {_line_list(sf.repaired_lines)})", RepairWarning,
                      stacklevel=stacklevel + 1)


def load_series_file(path, *, max_bad_fraction: float = MAX_BAD_FRACTION) -> np.ndarray:
    """The (L, 3) float64 samples of one series file, NaN samples repaired (with a warning)."""
    sf = read_series_file(path, max_bad_fraction=max_bad_fraction)
    warn_repaired(sf)
    return sf.values


def fix_length(values: np.ndarray, length: int):
    """(T, C) copy of `values` truncated or padded (last sample repeated); returns (array, padded)."""
    values = np.asarray(values)
    if values.ndim != 2 or values.shape[0] < 1:
        raise ValueError(f"series must be (L, C) with L >= 1, got shape {values.shape}")
    if values.shape[0] >= length:
        return np.array(values[:length], copy=True), False
    pad = np.repeat(values[-1:], length - values.shape[0], axis=0)
    return np.concatenate([values, pad], axis=0), True


def series_hash(values: np.ndarray) -> str:
    """Content hash of a parsed series (independent of line endings and number formatting,
    and of the sign of a zero)."""
    # `+ 0.0` turns -0.0 into 0.0 (IEEE: -0 + +0 = +0 in round-to-nearest) and leaves every
    # other value as it is: `-0 1 2` and `0 1 2` are one series (equal as numbers, the same
    # network input), so a conflicting label between them is refused as a duplicate's. (No
    # published file holds a -0: the shipped split.json hashes are unchanged.)
    a = np.ascontiguousarray(np.asarray(values, dtype=np.float64) + 0.0)
    return hashlib.sha1(a.tobytes() + str(a.shape).encode()).hexdigest()


def path_note(path) -> str:
    """Where a path that is not there led (for its error message): nothing for an absolute
    one; a relative one is read from the working directory, not from the file naming it; a
    leading `~` is a folder named `~` there (paths are read as written, never expanded)."""
    parts = Path(path).parts
    # (only a leading one: `/tmp/~x` or `x/~y` are ordinary names, read where they say)
    if parts and parts[0].startswith("~"):
        return (f" ('~' is not expanded: read as written, from the working directory "
                f"{os.getcwd()}; write the full path)")
    return "" if Path(path).is_absolute() else \
        f" (a relative path, read from the working directory {os.getcwd()})"


def folder_not_found(folder) -> str:
    """The message for a data folder that is not there, saying where a relative path led."""
    folder = Path(folder)
    if folder.is_file():
        return (f"{folder}: a file, not a data folder (give the folder that holds "
                f"{folder.name if folder.name == INDEX_NAME else INDEX_NAME})")
    return f"{folder}: data folder not found{path_note(folder)}"


def _name_text(name: str) -> str:
    """An index.txt file name for a message: as it is, or its repr where it holds a character
    that prints as nothing or as something else (a U+FEFF, the BOM of a second index file
    joined onto the first, read as `series file 240624-4.txt not found` of a file that is
    there; a zero-width space; a control character)."""
    return name if name.isprintable() else repr(name)


def read_index(folder, *, n: int = DEFAULT_N):
    """[(file name, label, line number)] from `folder/index.txt`, validated. A name is taken
    as written: a U+FEFF (BOM) is read past only at the start of the file (the module policy),
    one elsewhere (two index files joined) is part of its line's name, which the messages show
    escaped (`_name_text`)."""
    folder = Path(folder)
    index = folder / INDEX_NAME
    if not folder.is_dir():
        raise DataError(folder_not_found(folder))
    if not (index.exists() or index.is_symlink()):
        raise DataError(f"{index}: file not found (a labelled folder needs an index.txt)")
    entries = []
    seen = {}  # normalised name -> (line, name as listed)
    for lineno, line in enumerate(_read_lines(index, MAX_INDEX_BYTES), start=1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        if len(tokens) != 2:
            raise DataError(f"{index}:{lineno}: expected `<file> <label>`, got "
                            f"{short_text(line.strip())}")
        name, label_text = tokens
        # Plain ASCII digits only, as for the samples: int() also takes `0_1` and `２`.
        if not _INTEGER.fullmatch(label_text):
            raise DataError(f"{index}:{lineno}: label {short_text(label_text)} is not an "
                            "integer")
        label = int(label_text)
        if not -n <= label <= n:
            raise DataError(f"{index}:{lineno}: label {label} outside -{n}..{n}")
        if len(name) > 4096:  # (PATH_MAX: the messages below would echo it whole)
            raise DataError(f"{index}:{lineno}: file name {short_text(name)} is no file name")
        if "\0" in name:  # (os.stat's own ValueError, "embedded null byte", named nothing)
            raise DataError(f"{index}:{lineno}: file name {short_text(name)} holds a NUL byte: "
                            "no file is named so")
        shown = _name_text(name)
        if os.path.isabs(name) or ".." in Path(name).parts:
            # (a name, not a path: the folder's own symlinks are followed, see the docstring)
            raise DataError(f"{index}:{lineno}: file name {name!r} must be inside the folder")
        # `./a.txt` and `sub//a.txt` name the file `a.txt` / `sub/a.txt` do (no `..` here)
        key = os.path.normpath(name)
        if key in seen:
            first, as_listed = seen[key]
            also = "" if as_listed == name else f" (as {_name_text(as_listed)})"
            raise DataError(f"{index}:{lineno}: {shown} already listed on line {first}{also}")
        seen[key] = (lineno, name)
        try:  # (a FIFO would block its read for ever)
            there = regular_file_stat(folder / name) is not None
        except FileProblem as e:
            if e.is_folder:
                raise DataError(f"{index}:{lineno}: {shown} is a folder in {folder}, not a "
                                "series file") from None
            # (a name over 255 bytes, a symlink loop, ...: said, as a line)
            raise DataError(f"{index}:{lineno}: series file {shown} in {folder}"
                            f"{': cannot read:' if e.mode is None else ' is'} {e.text}") from None
        if not there:
            raise DataError(f"{index}:{lineno}: series file {shown} not found in {folder}") from None
        entries.append((name, label, lineno))
    if not entries:
        raise DataError(f"{index}: lists no series")
    return entries


@dc.dataclass
class _Loaded:
    sf: SeriesFile
    label: int | None
    digest: str


def index_stamp(folder):
    """What tells `folder/index.txt` apart from the next one written there: (st_dev, st_ino,
    st_mtime_ns, st_size), or None where it cannot be stat'ed (missing). Taken before the index
    is read, for `check_index_unchanged` after the last series file."""
    try:
        st = os.stat(Path(folder) / INDEX_NAME)
    except OSError:
        return None
    return st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size


def check_index_unchanged(folder, stamp) -> None:
    """DataError naming `folder` where its index.txt is gone or another file than the one
    `stamp` (`index_stamp`, taken before it was read) saw. `dataset generate --force` swaps a
    folder by removing its index.txt and series, then moving the new series in under the same
    names and a new index.txt last: a reader that read the old index and the files after the
    swap got the new series under the old labels, with no error (5500 of 7000 mislabelled)."""
    if stamp is None or index_stamp(folder) != stamp:
        raise DataError(f"{folder}: changed while it was read (a `dataset generate` rewriting "
                        "it?): rerun when it has finished")


def read_labelled_folder(folder, *, n: int = DEFAULT_N,
                         max_bad_fraction: float = MAX_BAD_FRACTION, min_length: int = 1,
                         min_length_why: str = "", max_length: int | None = None,
                         max_length_why: str = "") -> list[tuple[SeriesFile, int]]:
    """(series file, label) of every series `folder`'s index.txt lists, in its order
    (`read_series_file`; an error names the index line too), refused (DataError) where the
    index changed while the series were read (`check_index_unchanged`). No repair warnings:
    the caller's (`warn_repaired`). `max_length` None: no ceiling."""
    folder = Path(folder)
    out = []
    # (stat'ed before the index is read: a swap between the two reads as a change below)
    stamp = index_stamp(folder)
    for name, label, lineno in read_index(folder, n=n):
        try:
            sf = read_series_file(folder / name, max_bad_fraction=max_bad_fraction,
                                  min_length=min_length, min_length_why=min_length_why,
                                  max_length=max_length, max_length_why=max_length_why)
        except DataError as e:
            # a series the swap removed (or half wrote) is the rewrite, said as such
            check_index_unchanged(folder, stamp)
            raise DataError(f"{e} (listed in {folder / INDEX_NAME}:{lineno})") from None
        out.append((sf, label))
    check_index_unchanged(folder, stamp)
    return out


def _load_entries(folder: Path, labelled: bool, n: int, max_bad_fraction: float,
                  min_length: int, min_length_why: str, max_length: int,
                  max_length_why: str) -> list[_Loaded]:
    out = []
    lengths = dict(min_length=min_length, min_length_why=min_length_why,
                   max_length=max_length, max_length_why=max_length_why)
    if labelled:
        for sf, label in read_labelled_folder(folder, n=n, max_bad_fraction=max_bad_fraction,
                                              **lengths):
            out.append(_Loaded(sf, label, series_hash(sf.values)))
    else:
        names = sorted(p.name for p in folder.glob("*.txt") if p.name != INDEX_NAME)
        if not names:
            raise DataError(f"{folder}: no series files (*.txt)")
        for name in names:
            # (a FIFO among them is refused before it is opened: `read_regular_file`)
            sf = read_series_file(folder / name, max_bad_fraction=max_bad_fraction, **lengths)
            out.append(_Loaded(sf, None, series_hash(sf.values)))
    return out


def load_folders(paths, length: int = DEFAULT_LENGTH, *, n: int = DEFAULT_N,
                 labelled: bool | None = True, normalize=None,
                 max_bad_fraction: float = MAX_BAD_FRACTION, min_length: int | None = None,
                 deduplicate: bool = True, warn: bool = True,
                 min_length_why: str = "", max_length: int | None = None,
                 max_length_why: str = "") -> Dataset:
    """Load several folders as one Dataset, identical series kept once (first occurrence).

    `labelled`: True needs `index.txt`; False reads every `*.txt` without labels; None picks per
    folder (index.txt present or not; all folders must agree). `normalize`: None (raw counts) or
    `(mean, std)` per channel. `min_length`: shortest series accepted (default `length // 2`;
    `min_length_why`: where a given one comes from, for the too-short message). `max_length`:
    longest series accepted (default `2 * length`: the model would read under half of a longer
    one; `max_length_why` as `min_length_why`).
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise DataError("no data folder given")
    if length < 1:
        raise ValueError(f"length must be >= 1, got {length}")
    kinds = []
    for p in paths:
        if not p.is_dir():
            raise DataError(folder_not_found(p))
        # (any index.txt, also one that is no regular file: read_index refuses that by name)
        index = p / INDEX_NAME
        kinds.append(index.exists() or index.is_symlink() if labelled is None
                     else bool(labelled))
    if len(set(kinds)) > 1:
        raise DataError(f"mixing labelled and unlabelled folders: {[str(p) for p in paths]}")
    is_labelled = kinds[0]
    kept: list[_Loaded] = []
    by_hash = {}
    duplicates = []
    why = min_length_why
    if min_length is None:
        # (a T beyond the recordings otherwise reads as short files)
        min_length = max(1, length // 2)
        why = f"the floor is half the series length T = {length}: perception.length, or the model's"
    max_why = max_length_why
    if max_length is None:
        # A series of a faster sample rate (90 Hz: 133-137 samples) was read by its first T
        # samples, the rest before contact, and gave 80 % false stops in a bank study without
        # a word; the physics tier refuses such strokes too (twin.scenario_fit).
        max_length = 2 * length
        max_why = (f"the ceiling is twice the series length T = {length}, perception.length "
                   f"or the model's: the model reads only the first {length} samples, under "
                   "half of this series; recorded at a higher sample rate?")
    for p in paths:
        for item in _load_entries(p, is_labelled, n, max_bad_fraction, min_length, why,
                                  max_length, max_why):
            first = by_hash.get(item.digest)
            if first is not None and deduplicate:
                if first.label != item.label:
                    raise DataError(f"{item.sf.path}: labelled {item.label}, but its values "
                                    f"are identical to {first.sf.path}, labelled {first.label}")
                duplicates.append([item.sf.path, first.sf.path])
                continue
            by_hash.setdefault(item.digest, item)
            kept.append(item)
    series = np.empty((len(kept), length, 3), dtype=np.float32)
    tail = np.empty((len(kept), TAIL_SAMPLES, 3), dtype=np.float32)
    padded = np.zeros(len(kept), dtype=bool)
    lengths = np.zeros(len(kept), dtype=np.int64)
    repaired = np.zeros(len(kept), dtype=np.int64)
    for i, item in enumerate(kept):
        # The 10 % limit also holds for the samples the model reads: a long file could
        # otherwise hide a mostly made-up window under its many good samples.
        window = min(length, item.sf.values.shape[0])
        in_window = [k for k in item.sf.repaired_index if k < length]
        if len(in_window) > max_bad_fraction * window:
            lines = [ln for k, ln in zip(item.sf.repaired_index, item.sf.repaired_lines,
                                         strict=True) if k < length]
            raise DataError(f"{item.sf.path}:{lines[0]}: {len(in_window)} of the first {window} "
                            f"samples (the ones the model reads) are NaN/inf (more than "
                            f"{max_bad_fraction:.0%}); lines {_line_list(lines)}")
        # (one fixed-length copy: the window and the tail after it, padded alike)
        full, _ = fix_length(item.sf.values, length + TAIL_SAMPLES)
        series[i], tail[i] = full[:length], full[length:]
        padded[i] = item.sf.values.shape[0] < length
        lengths[i] = item.sf.values.shape[0]
        peak = float(np.abs(item.sf.values).max(initial=0.0))
        if warn and peak > PLAUSIBLE_COUNTS:
            warnings.warn(f"{item.sf.path}: samples up to {peak:.3g} counts, far beyond any "
                          f"sensor reading (the recordings peak at 607; over "
                          f"{PLAUSIBLE_COUNTS:g} is not one): a unit mix-up or a garbled "
                          "stream? Its class means nothing", RangeWarning, stacklevel=2)
        if item.sf.repaired:
            repaired[i] = item.sf.repaired
            if warn:
                warn_repaired(item.sf)
    if normalize is not None:
        mean, std = normalize
        series = normalize_series(series, mean, std)
        tail = normalize_series(tail, mean, std)
    labels = np.array([it.label for it in kept], dtype=np.int64) if is_labelled else None
    return Dataset(series=series, labels=labels, files=[it.sf.path for it in kept],
                   lengths=lengths, padded=padded, repaired_nan=int(repaired.sum()),
                   duplicates=duplicates, hashes=[it.digest for it in kept], n=n,
                   repaired=repaired, tail=tail)


def load_folder(path, length: int = DEFAULT_LENGTH, **kwargs) -> Dataset:
    """Load one published-format folder (see the module policy); kwargs as `load_folders`."""
    return load_folders([path], length, **kwargs)


def channel_stats(series: np.ndarray):
    """Per-channel (mean, std) over all samples of (N, T, 3) series; std floored at 1e-6."""
    flat = np.asarray(series, dtype=np.float64).reshape(-1, series.shape[-1])
    return flat.mean(axis=0), np.maximum(flat.std(axis=0), 1e-6)


def normalize_series(series: np.ndarray, mean, std) -> np.ndarray:
    mean = np.asarray(mean, dtype=np.float32)
    std = np.asarray(std, dtype=np.float32)
    return ((np.asarray(series, dtype=np.float32) - mean) / std).astype(np.float32)


def _format_value(v: float) -> str:
    text = f"{v:.6g}"
    return "0" if text == "-0" else text


def _as_label(v):
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return int(v)
    if isinstance(v, (float, np.floating)) and float(v).is_integer():
        return int(v)
    return v  # rejected below with the series' name


def write_folder(path, series_list, labels, names=None, *, n: int = DEFAULT_N,
                 overwrite: bool = False) -> Path:
    """Write series in the published format: `index.txt` plus one `x y z` file per series.

    `series_list`: sequence of (L, 3) arrays (finite; L may differ); `labels`: ints in -n..n;
    `names`: file names (default `00000.txt`, ...). LF line endings, 6 significant digits.
    An existing index.txt is replaced only with `overwrite=True`.
    """
    folder = Path(path)
    series_list = list(series_list)
    labels = [_as_label(v) for v in labels]
    if len(labels) != len(series_list):
        raise ValueError(f"{len(series_list)} series but {len(labels)} labels")
    if names is None:
        names = [f"{i:05d}.txt" for i in range(len(series_list))]
    names = [str(s) for s in names]
    if len(names) != len(series_list):
        raise ValueError(f"{len(series_list)} series but {len(names)} names")
    if len(set(names)) != len(names):
        raise ValueError("file names must be unique")
    arrays = []
    for i, (name, s, label) in enumerate(zip(names, series_list, labels, strict=True)):
        if not name or name == INDEX_NAME or "/" in name or "\\" in name or name.startswith(".") \
                or any(ch.isspace() for ch in name):
            raise ValueError(f"series {i}: bad file name {name!r}")
        if not isinstance(label, int) or not -n <= label <= n:
            raise ValueError(f"series {i} ({name}): label {label!r} is not an integer in "
                             f"-{n}..{n}")
        a = np.asarray(s, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 1:
            raise ValueError(f"series {i} ({name}): shape {a.shape}, expected (L, 3)")
        if not np.isfinite(a).all():
            raise ValueError(f"series {i} ({name}): contains NaN/inf")
        arrays.append(a)
    folder.mkdir(parents=True, exist_ok=True)
    index = folder / INDEX_NAME
    if index.exists() and not overwrite:
        raise FileExistsError(f"{index} exists (pass overwrite=True to replace the folder's index)")
    for name, a in zip(names, arrays, strict=True):
        lines = [" ".join(_format_value(v) for v in row) for row in a]
        (folder / name).write_text("\n".join(lines) + "\n", encoding="utf-8")
    index.write_text("".join(f"{name} {label}\n" for name, label in zip(names, labels,
                                                                         strict=True)),
                     encoding="utf-8")
    return folder


def stratified_split(labels: np.ndarray, fraction: float, seed: int):
    """(train_idx, valid_idx): about `fraction` of each class held out, at least one per class
    with two or more members; seeded via numpy SeedSequence.

    Each class is shuffled in the order of `labels` (a Dataset's load order: its folders', then
    each index.txt's lines), so the same series in another order are split otherwise: the
    order is part of a training recipe (`perception train` records it in its command). Kept so
    that the shipped models' split.json stays reproducible by their recorded commands."""
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"validation fraction must lie in (0, 1), got {fraction}")
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    labels = np.asarray(labels)
    train, valid = [], []
    for c in np.unique(labels):
        idx = np.flatnonzero(labels == c)
        idx = idx[rng.permutation(len(idx))]
        k = int(math.floor(fraction * len(idx) + 0.5))
        if len(idx) >= 2:
            k = min(max(k, 1), len(idx) - 1)
        else:
            k = 0
        valid.extend(idx[:k].tolist())
        train.extend(idx[k:].tolist())
    return np.array(sorted(train), dtype=np.int64), np.array(sorted(valid), dtype=np.int64)


def stratified_kfold(labels: np.ndarray, folds: int, seed: int):
    """`folds` (train_idx, valid_idx) pairs: each class is shuffled (seeded) and dealt round-robin
    over the folds, so every series is validated exactly once and fold class counts differ by
    at most one. As `stratified_split`, the folds follow the order of `labels` (the load
    order): the same series in another order fall into other folds."""
    labels = np.asarray(labels)
    if folds < 2:
        raise ValueError(f"folds must be >= 2, got {folds}")
    if len(labels) < folds:
        raise ValueError(f"{len(labels)} series cannot fill {folds} folds")
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    fold_of = np.empty(len(labels), dtype=np.int64)
    offset = 0
    for c in np.unique(labels):
        idx = np.flatnonzero(labels == c)
        idx = idx[rng.permutation(len(idx))]
        fold_of[idx] = (np.arange(len(idx)) + offset) % folds
        offset += len(idx)  # rotate so small classes do not all start in fold 0
    return [(np.flatnonzero(fold_of != f), np.flatnonzero(fold_of == f)) for f in range(folds)]


# The published recordings are named <YYMMDD>-<number>.txt: one date = one recording session
# (sensor mounting, zeroing and the edge search P_L/P_R that the labels are measured from).
_SESSION_NAME = re.compile(r"^(\d{6})-\d+$")


def session_of(path) -> str:
    """Recording session of a series file: the date of a published name (``240623-105.txt`` ->
    ``240623``), otherwise the name of the folder holding the file."""
    p = Path(path)
    m = _SESSION_NAME.match(p.stem)
    # abspath: a file given as `x.txt` or `../x.txt` is named for the folder it is in, never
    # "" or ".." (`..` folded, symlinks kept: the name the user sees)
    return m.group(1) if m else Path(os.path.abspath(p)).parent.name


def session_named_by(path) -> str:
    """How :func:`session_of` named `path`'s session: "file name" or "folder"."""
    return "file name" if _SESSION_NAME.match(Path(path).stem) else "folder"


def recording_number(path) -> int | None:
    """Number of a published series name (``240623-105.txt`` -> 105): the recording order within
    its session. None for any other name."""
    p = Path(path)
    return int(p.stem.rsplit("-", 1)[1]) if _SESSION_NAME.match(p.stem) else None


def session_folds(files) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Leave-one-session-out folds: ``(session, train_idx, valid_idx)`` per session of `files`
    (sorted by session name). Needs at least two sessions."""
    sessions = np.array([session_of(f) for f in files])
    names = sorted(set(sessions.tolist()))
    if len(names) < 2:
        raise ValueError(f"leave-one-session-out needs at least two recording sessions, found "
                         f"{names or 'none'} (session = the YYMMDD prefix of the file name, "
                         "else its folder)")
    return [(name, np.flatnonzero(sessions != name), np.flatnonzero(sessions == name))
            for name in names]


def blocked_kfold(files, labels, folds: int):
    """`folds` (train_idx, valid_idx) pairs, as `stratified_kfold` gives, that hold out strokes
    away from the trained ones: the published sessions were recorded in runs of one region,
    stepping the offset 0.05 mm per file, so stratified folds put nearly every held-out stroke's
    file-number neighbour in training. (Only where file numbers follow the offset: a twin
    dataset's `twin-N` series, offsets drawn at random, have no `YYMMDD-N` number and keep their
    index order, so there the blocked folds hold out strokes no farther than stratified ones.)

    The fold rule (fixed, so blocked figures stay comparable between runs): the series are
    sorted by (session, number), `session_of` and `recording_number` of the file name, a name
    that does not parse numbered by its order in `files`; that order is cut into runs of
    consecutive series of one session and one label, indexed r = 0, 1, ... in it; series j
    (0-based) of run r, of length L, goes to fold (j * folds // L + r) % folds. So each run is
    cut into up to `folds` consecutive parts, and the shift r spreads short runs over the folds.
    Deterministic (no seed). Raises ValueError where a fold would hold no series."""
    labels = np.asarray(labels)
    if folds < 2:
        raise ValueError(f"folds must be >= 2, got {folds}")
    if len(files) != len(labels):
        raise ValueError(f"{len(files)} files but {len(labels)} labels")
    if len(labels) < folds:
        raise ValueError(f"{len(labels)} series cannot fill {folds} folds")
    sessions = [session_of(f) for f in files]
    numbers = [recording_number(f) for f in files]
    # (index last: equal (session, number) keep their order in `files`)
    order = sorted(range(len(files)), key=lambda i: (sessions[i], i if numbers[i] is None
                                                     else numbers[i], i))
    fold_of = np.empty(len(files), dtype=np.int64)
    runs = 0
    for r, (_, group) in enumerate(itertools.groupby(order,
                                                     key=lambda i: (sessions[i], labels[i]))):
        run = list(group)
        for j, i in enumerate(run):
            fold_of[i] = (j * folds // len(run) + r) % folds
        runs = r + 1
    empty = [f for f in range(folds) if not (fold_of == f).any()]
    if empty:
        raise ValueError(f"blocked {folds}-fold split: fold(s) {', '.join(map(str, empty))} "
                         f"would hold no series ({len(labels)} series in {runs} run(s) of one "
                         "session and one label, each cut into consecutive parts): use fewer "
                         "folds")
    return [(np.flatnonzero(fold_of != f), np.flatnonzero(fold_of == f)) for f in range(folds)]


def concat(a: Dataset, b: Dataset) -> Dataset:
    """`a` followed by `b` (both labelled, same length)."""
    if a.length != b.length:
        raise ValueError(f"cannot join series of length {a.length} and {b.length}")
    return Dataset(series=np.concatenate([a.series, b.series]),
                   labels=np.concatenate([a.labels, b.labels]), files=a.files + b.files,
                   lengths=np.concatenate([a.lengths, b.lengths]),
                   padded=np.concatenate([a.padded, b.padded]),
                   repaired_nan=a.repaired_nan + b.repaired_nan,
                   duplicates=a.duplicates + b.duplicates, hashes=a.hashes + b.hashes, n=a.n,
                   repaired=np.concatenate([a.repaired, b.repaired]),
                   # the shorter tail of the two (a time shift past it holds the last sample)
                   tail=np.concatenate([t[:, :min(a.tail.shape[1], b.tail.shape[1])]
                                        for t in (a.tail, b.tail)]))

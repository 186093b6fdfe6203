import math
import warnings

import numpy as np
import pytest

from perception import data as D


def _series_text(rows, newline="\n", final_newline=True):
    text = newline.join(" ".join(str(v) for v in r) for r in rows)
    return text + (newline if final_newline else "")


def _rows(length=70, base=0.0):
    t = np.arange(length, dtype=float)
    return [[round(base + 2.0 * i, 2), round(-1.5 * i, 2), round(0.5 * i, 2)] for i in t]


def _folder(tmp_path, files, index_lines, newline="\n", final_newline=True, name="set"):
    folder = tmp_path / name
    folder.mkdir()
    for fname, content in files.items():
        (folder / fname).write_bytes(content.encode() if isinstance(content, str) else content)
    idx = newline.join(index_lines) + (newline if final_newline else "")
    (folder / "index.txt").write_bytes(idx.encode())
    return folder


def test_crlf_and_no_final_newline(tmp_path):
    files = {"a.txt": _series_text(_rows(70), "\r\n"),
             "b.txt": _series_text(_rows(68, 1.0), "\r\n", final_newline=False)}
    folder = _folder(tmp_path, files, ["a.txt 2", "b.txt -3"], "\r\n", final_newline=False)
    ds = D.load_folder(folder)
    assert ds.series.shape == (2, 66, 3)
    assert ds.series.dtype == np.float32
    assert ds.labels.tolist() == [2, -3]
    assert ds.padded.tolist() == [False, False]
    assert ds.lengths.tolist() == [70, 68]
    np.testing.assert_allclose(ds.series[1, :, 0], np.array(_rows(68, 1.0))[:66, 0], rtol=1e-6)


def test_blank_lines_are_skipped(tmp_path):
    text = _series_text(_rows(67)).replace("\n", "\n\n", 5)
    folder = _folder(tmp_path, {"a.txt": "\n" + text + "\n  \n"}, ["", "a.txt 0", "  ", ""])
    ds = D.load_folder(folder)
    assert len(ds) == 1 and ds.lengths[0] == 67


def test_short_series_padded_with_last_sample_and_flagged(tmp_path):
    rows = _rows(60)
    folder = _folder(tmp_path, {"a.txt": _series_text(rows)}, ["a.txt 1"])
    ds = D.load_folder(folder)
    assert ds.padded.tolist() == [True]
    np.testing.assert_allclose(ds.series[0, 59:], np.repeat([rows[-1]], 7, axis=0), rtol=1e-6)


def test_too_short_series_is_an_error(tmp_path):
    folder = _folder(tmp_path, {"a.txt": _series_text(_rows(10))}, ["a.txt 1"])
    with pytest.raises(D.DataError, match=r"a\.txt: 10 samples, need at least 33"):
        D.load_folder(folder)


def test_isolated_nan_repaired_by_interpolation_and_counted(tmp_path):
    rows = _rows(70)
    rows[10] = ["NaN", rows[10][1], "nan"]
    rows[40] = [rows[40][0], "NaN", rows[40][2]]
    folder = _folder(tmp_path, {"a.txt": _series_text(rows, "\r\n")}, ["a.txt 0"])
    with pytest.warns(D.RepairWarning, match=r"a\.txt: repaired 2 NaN/inf sample\(s\).*lines 11, 41"):
        ds = D.load_folder(folder)
    assert ds.repaired_nan == 2 and ds.subset([0]).repaired_nan == 2
    assert ds.subset([]).repaired_nan == 0
    assert np.isfinite(ds.series).all()
    # linear ramps: interpolation restores the exact values
    assert ds.series[0, 10, 0] == pytest.approx(20.0)
    assert ds.series[0, 10, 2] == pytest.approx(5.0)
    assert ds.series[0, 40, 1] == pytest.approx(-60.0)
    # the good value on a partly bad line is kept
    assert ds.series[0, 10, 1] == pytest.approx(-15.0)


def test_nan_at_the_ends_takes_the_nearest_value():
    a = np.array([[np.nan, 1.0], [2.0, 2.0], [3.0, np.nan]])
    np.testing.assert_allclose(D.repair_bad_samples(a), [[2.0, 1.0], [2.0, 2.0], [3.0, 2.0]])


def test_too_many_nan_is_an_error_naming_file_and_line(tmp_path):
    rows = _rows(70)
    for i in range(5, 13):  # 8 of 70 > 10 %
        rows[i] = ["NaN", "NaN", "NaN"]
    folder = _folder(tmp_path, {"bad.txt": _series_text(rows)}, ["bad.txt 1"])
    with pytest.raises(D.DataError, match=r"bad\.txt:6: 8 of 70 samples are NaN"):
        D.load_folder(folder)


def test_exactly_ten_percent_nan_is_repaired(tmp_path):
    """The policy's limit is "more than 10 %": 7 of a 70-sample file (3 of them in the 66 the
    model reads) and 46 of a 460-sample window pass; 47 of 460 do not."""
    rows = _rows(70)
    for i in range(63, 70):
        rows[i] = ["NaN", "NaN", "NaN"]
    folder = _folder(tmp_path, {"ok.txt": _series_text(rows)}, ["ok.txt 1"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", D.RepairWarning)
        assert D.load_folder(folder).repaired_nan == 7
    long_rows = _rows(500)
    for i in range(0, 46):
        long_rows[i] = ["NaN", "NaN", "NaN"]
    folder = _folder(tmp_path, {"long.txt": _series_text(long_rows)}, ["long.txt 1"],
                     name="long")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", D.RepairWarning)
        assert D.load_folder(folder, 460).repaired_nan == 46
    long_rows[46] = ["NaN", "NaN", "NaN"]
    folder = _folder(tmp_path, {"long.txt": _series_text(long_rows)}, ["long.txt 1"],
                     name="long47")
    with pytest.raises(D.DataError, match=r"long\.txt:1: 47 of the first 460 samples"):
        D.load_folder(folder, 460)


def test_the_nan_limit_holds_in_the_window_the_model_reads(tmp_path):
    rows = _rows(500)
    for i in range(0, 45):  # 9 % of the file, but 45 of the 66 samples the TCN reads
        rows[i] = ["NaN", "NaN", "NaN"]
    folder = _folder(tmp_path, {"long.txt": _series_text(rows)}, ["long.txt 1"])
    with pytest.raises(D.DataError, match=r"long\.txt:1: 45 of the first 66 samples"):
        D.load_folder(folder, 66, max_length=500)  # (over the default ceiling, 2T = 132)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", D.RepairWarning)
        assert D.load_folder(folder, 460).repaired_nan == 45  # 45 of 460: within 10 %


def test_the_window_limit_counts_only_the_samples_the_model_reads(tmp_path):
    """6 NaN in the first 66 samples (6.6 allowed) and one more at sample 67, the first the
    model does not read: the window holds 6, the series loads."""
    rows = _rows(100)
    for i in (*range(10, 16), 66):
        rows[i] = ["NaN", "NaN", "NaN"]
    folder = _folder(tmp_path, {"edge.txt": _series_text(rows)}, ["edge.txt 1"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", D.RepairWarning)
        assert D.load_folder(folder, 66).repaired_nan == 7
    rows[20] = ["NaN", "NaN", "NaN"]  # a 7th inside the window is one too many
    folder = _folder(tmp_path, {"edge.txt": _series_text(rows)}, ["edge.txt 1"], name="seven")
    with pytest.raises(D.DataError, match=r"edge\.txt:11: 7 of the first 66 samples"):
        D.load_folder(folder, 66)


def test_numbers_beyond_float32_count_as_inf(tmp_path):
    rows = _rows(70)
    rows[20] = ["1e300", "0", "0"]  # finite in float64, inf once cast to the model's float32
    folder = _folder(tmp_path, {"big.txt": _series_text(rows)}, ["big.txt 1"])
    with pytest.warns(D.RepairWarning, match=r"big\.txt: repaired 1"):
        ds = D.load_folder(folder)
    assert np.isfinite(ds.series).all() and ds.repaired_nan == 1
    stroke = np.zeros((30, 3))
    stroke[7, 0] = 1e300
    out = D.repaired_in_memory(stroke, "stroke 1")
    assert np.isfinite(out.astype(np.float32)).all() and out[7, 0] == 0.0


def test_wrong_column_count_names_file_and_line(tmp_path):
    rows = _rows(70)
    text = _series_text(rows).splitlines()
    text[6] = "1.0 2.0"
    folder = _folder(tmp_path, {"c.txt": "\n".join(text)}, ["c.txt 1"])
    with pytest.raises(D.DataError, match=r"c\.txt:7: expected 3 columns `x y z`, got 2"):
        D.load_folder(folder)


@pytest.mark.parametrize("glitch", ["NaN NaN", "nan", "NaN\tNaN"])
def test_a_short_all_nan_line_is_a_dropped_sample_repaired(tmp_path, glitch):
    """A dropped reading written with fewer NaN tokens (the published README calls its glitch
    a `NaN NaN` sample): no value survives, so it is repaired like `NaN NaN NaN`, while a
    short line with a number stays an error."""
    lines = _series_text(_rows(70)).splitlines()
    lines[9] = glitch
    folder = _folder(tmp_path, {"g.txt": "\r\n".join(lines)}, ["g.txt 1"])
    with pytest.warns(D.RepairWarning, match=r"g\.txt: repaired 1 NaN/inf sample\(s\) by "
                                             r"interpolation \(lines 10\)"):
        ds = D.load_folder(folder)
    assert ds.repaired_nan == 1 and np.isfinite(ds.series).all()
    rows = np.array(_rows(70), dtype=float)
    np.testing.assert_allclose(ds.series[0, 9], (rows[8] + rows[10]) / 2, rtol=1e-6)
    lines[9] = "NaN 1.0"
    folder = _folder(tmp_path, {"g.txt": "\n".join(lines)}, ["g.txt 1"], name="mixed")
    with pytest.raises(D.DataError, match=r"g\.txt:10: expected 3 columns `x y z`, got 2"):
        D.load_folder(folder)


@pytest.mark.parametrize("end, bom", [(b"\n", b""), (b"\r\n", b""), (b"\r", b""),
                                      (b"\n", b"\xef\xbb\xbf")])
def test_a_byte_that_is_not_utf8_names_its_line_whatever_the_line_ends(tmp_path, end, bom):
    lines = _series_text(_rows(70)).splitlines()
    raw = bom + end.join(s.encode() for s in lines[:4]) + end + b"1.0 \xff 2.0" + end
    (tmp_path / "u.txt").write_bytes(raw)
    with pytest.raises(D.DataError, match=r"u\.txt:5: not UTF-8 text"):
        D.load_series_file(tmp_path / "u.txt")


@pytest.mark.parametrize("token", ["abc", "1_000", "\u0661\u0662", "0x1f", "1e"])
def test_non_numeric_token_names_file_and_line(tmp_path, token):
    """Python's float() takes "1_000" and Arabic-Indic digits; no sensor writes them."""
    text = _series_text(_rows(70)).splitlines()
    text[3] = f"1.0 {token} 2.0"
    folder = _folder(tmp_path, {"d.txt": "\r\n".join(text)}, ["d.txt 1"])
    with pytest.raises(D.DataError, match=rf"d\.txt:4: not a number: '{token}'"):
        D.load_folder(folder)


def test_parse_number_takes_what_sensors_write():
    for token, value in (("12", 12.0), ("-3.5", -3.5), ("+.5", 0.5), ("1e3", 1000.0),
                         ("2.E-1", 0.2), ("7.", 7.0)):
        assert D.parse_number(token) == value
    assert math.isnan(D.parse_number("NaN")) and D.parse_number("-inf") == -math.inf


@pytest.mark.parametrize("label, why", [("4", r"label 4 outside -3\.\.3"),
                                        ("-7", r"label -7 outside"),
                                        ("1.5", r"label '1\.5' is not an integer"),
                                        ("R1", r"label 'R1' is not an integer"),
                                        ("0_1", r"label '0_1' is not an integer"),
                                        ("\uff12", r"label .\uff12. is not an integer")])
def test_bad_label_names_index_line(tmp_path, label, why):
    files = {"a.txt": _series_text(_rows(70)), "b.txt": _series_text(_rows(70, 2.0))}
    folder = _folder(tmp_path, files, ["a.txt 1", f"b.txt {label}"])
    with pytest.raises(D.DataError, match=r"index\.txt:2: " + why):
        D.load_folder(folder)


def test_missing_series_file_and_index(tmp_path):
    folder = _folder(tmp_path, {"a.txt": _series_text(_rows(70))}, ["a.txt 1", "gone.txt 0"])
    with pytest.raises(D.DataError, match=r"index\.txt:2: series file gone\.txt not found"):
        D.load_folder(folder)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(D.DataError, match=r"index\.txt: file not found"):
        D.load_folder(empty)
    with pytest.raises(D.DataError, match="data folder not found"):
        D.load_folder(tmp_path / "nowhere")
    # The index file given for its folder: say so, not "not found".
    with pytest.raises(D.DataError, match=r"index\.txt: a file, not a data folder \(give the "
                                          r"folder that holds index\.txt\)"):
        D.load_folder(folder / "index.txt")


def _rewrite_as_generate_swaps(folder, files, index_lines):
    """What `dataset generate --force`'s swap (twin.dataset._swap) does to `folder`: the new
    files staged beside it, then the old index.txt and series removed, the new series moved in
    under the same names, the new index.txt last."""
    import os

    stage = folder / ".writing-1"
    stage.mkdir()
    for name, text in files.items():
        (stage / name).write_text(text)
    (stage / "index.txt").write_text("".join(line + "\n" for line in index_lines))
    (folder / "index.txt").unlink()
    for old in folder.glob("*.txt"):
        old.unlink()
    for name in [*files, "index.txt"]:
        os.replace(stage / name, folder / name)
    stage.rmdir()


@pytest.mark.parametrize("when", ["first", "last", "index gone"])
def test_a_folder_rewritten_while_it_is_read_is_refused(tmp_path, monkeypatch, when):
    # The old dataset: a.txt labelled 1, b.txt 2; the new one has other series under the
    # same names and other labels. A reader that read the old index before the swap and the
    # series after it took the new series under the old labels, with no error.
    names = [f"{k}.txt" for k in "abcd"]
    old = {name: _series_text(_rows(70, i)) for i, name in enumerate(names)}
    folder = _folder(tmp_path, old, [f"{name} {i - 1}" for i, name in enumerate(names)])
    assert D.load_folder(folder).labels.tolist() == [-1, 0, 1, 2]  # a normal load: whole
    new = {name: _series_text(_rows(70, 50 + i)) for i, name in enumerate(names)}
    new_index = [f"{name} {-i}" for i, name in enumerate(names)]
    real = D.read_series_file
    calls = []

    def read_during_swap(path, **kwargs):
        calls.append(path)
        if when == "first" and len(calls) == 1:
            _rewrite_as_generate_swaps(folder, new, new_index)  # before the first series
        if when == "last" and len(calls) == len(names):
            _rewrite_as_generate_swaps(folder, new, new_index)  # before the last one
        if when == "index gone" and len(calls) == 2:
            (folder / "index.txt").unlink()  # mid-swap: the old index gone, series not yet
        return real(path, **kwargs)

    monkeypatch.setattr(D, "read_series_file", read_during_swap)
    with pytest.raises(D.DataError, match=rf"^{folder}: changed while it was read \(a `dataset "
                                          r"generate` rewriting it\?\): rerun when it has "
                                          r"finished$"):
        D.load_folders([folder])
    # read again once the rewrite finished: the new dataset, whole
    if when != "index gone":
        ds = D.load_folders([folder])
        assert ds.labels.tolist() == [0, -1, -2, -3]
        assert ds.hashes == [D.series_hash(real(folder / name).values) for name in names]


def test_a_series_the_rewrite_removed_is_named_as_the_rewrite(tmp_path, monkeypatch):
    # The swap removed the old series (and index) after the reader read the index: "changed
    # while it was read", not a bare "file not found" under the old index's line.
    folder = _folder(tmp_path, {"a.txt": _series_text(_rows(70)),
                                "b.txt": _series_text(_rows(70, 3))}, ["a.txt 1", "b.txt 2"])
    real = D.read_series_file

    def read_during_swap(path, **kwargs):
        if path.name == "b.txt":
            (folder / "index.txt").unlink()
            (folder / "b.txt").unlink()
        return real(path, **kwargs)

    monkeypatch.setattr(D, "read_series_file", read_during_swap)
    with pytest.raises(D.DataError, match="changed while it was read"):
        D.load_folders([folder])


def test_index_line_shape_and_duplicate_names(tmp_path):
    folder = _folder(tmp_path, {"a.txt": _series_text(_rows(70))}, ["a.txt 1 extra"])
    with pytest.raises(D.DataError, match=r"index\.txt:1: expected `<file> <label>`"):
        D.load_folder(folder)
    folder2 = _folder(tmp_path, {"a.txt": _series_text(_rows(70))}, ["a.txt 1", "a.txt 1"],
                      name="dup")
    with pytest.raises(D.DataError, match=r"index\.txt:2: a\.txt already listed on line 1"):
        D.load_folder(folder2)


def test_duplicates_across_folders_kept_once(tmp_path):
    same = _series_text(_rows(70))
    f1 = _folder(tmp_path, {"a.txt": same, "b.txt": _series_text(_rows(70, 5))},
                 ["a.txt 1", "b.txt 2"], name="one")
    # same values with CRLF line endings still count as identical
    f2 = _folder(tmp_path, {"x.txt": same.replace("\n", "\r\n"),
                            "y.txt": _series_text(_rows(70, 9))}, ["x.txt 1", "y.txt 0"],
                 name="two")
    ds = D.load_folders([f1, f2])
    assert len(ds) == 3
    assert [p.split("/")[-1] for p in ds.files] == ["a.txt", "b.txt", "y.txt"]
    assert len(ds.duplicates) == 1 and ds.duplicates[0][0].endswith("x.txt")
    # A subset reports only the copies of series it holds (a.txt's, not b.txt/y.txt's).
    assert ds.subset([0]).duplicates == ds.duplicates and ds.subset([1, 2]).duplicates == []
    f3 = _folder(tmp_path, {"z.txt": same}, ["z.txt -1"], name="three")
    with pytest.raises(D.DataError, match=r"z\.txt: labelled -1, but its values are identical to "
                                          r".*a\.txt, labelled 1$"):
        D.load_folders([f1, f3])


def test_a_signed_zero_is_the_same_series(tmp_path):
    """series_hash hashed float64 bytes: `-0 1 2` and `0 1 2` (equal numbers, one network
    input) hashed apart, so a copy labelled otherwise loaded in silence and one labelled alike
    was kept twice."""
    rows = _series_text(_rows(70, 3.0)[1:])
    files = {"p.txt": "-0 1 2\n" + rows, "q.txt": "0 1 2\n" + rows, "r.txt": "0.0 1 2\n" + rows}
    assert D.series_hash(np.array([[-0.0, 1, 2]])) == D.series_hash(np.array([[0.0, 1, 2]]))
    conflicting = _folder(tmp_path, files, ["p.txt 1", "q.txt 2"], name="conflicting")
    with pytest.raises(D.DataError, match=r"q\.txt: labelled 2, but its values are identical "
                                          r"to .*p\.txt, labelled 1$"):
        D.load_folder(conflicting)
    alike = D.load_folder(_folder(tmp_path, files, ["p.txt 1", "r.txt 1"], name="alike"))
    assert len(alike) == 1 and alike.duplicates[0][0].endswith("r.txt")


def test_write_folder_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    series = [rng.normal(0, 30, size=(n, 3)) for n in (66, 70, 72)]
    out = D.write_folder(tmp_path / "w", series, [-3, 0, 3], names=["p.txt", "q.txt", "r.txt"])
    ds = D.load_folder(out, length=66)
    assert ds.labels.tolist() == [-3, 0, 3]
    np.testing.assert_allclose(ds.series[1], series[1][:66], rtol=1e-5, atol=1e-4)
    with pytest.raises(FileExistsError):
        D.write_folder(tmp_path / "w", series, [0, 0, 0])
    D.write_folder(tmp_path / "w", series[:1], [1], overwrite=True)
    assert D.load_folder(tmp_path / "w").labels.tolist() == [1]
    with pytest.raises(ValueError, match="label 5"):
        D.write_folder(tmp_path / "x", series[:1], [5])
    with pytest.raises(ValueError, match="NaN"):
        D.write_folder(tmp_path / "y", [np.full((66, 3), np.nan)], [0])
    with pytest.raises(ValueError, match="shape"):
        D.write_folder(tmp_path / "z", [np.zeros((66, 2))], [0])


def test_unlabelled_folder(tmp_path):
    folder = tmp_path / "u"
    folder.mkdir()
    (folder / "1.txt").write_text(_series_text(_rows(66)))
    (folder / "2.txt").write_text(_series_text(_rows(70, 3)))
    ds = D.load_folder(folder, labelled=False)
    assert ds.labels is None and len(ds) == 2
    with pytest.raises(D.DataError, match="index.txt"):
        D.load_folder(folder)


def test_normalisation_optional():
    x = np.random.default_rng(0).normal(5, 3, size=(10, 66, 3)).astype(np.float32)
    mean, std = D.channel_stats(x)
    y = D.normalize_series(x, mean, std)
    np.testing.assert_allclose(y.reshape(-1, 3).mean(0), 0, atol=1e-4)
    np.testing.assert_allclose(y.reshape(-1, 3).std(0), 1, atol=1e-4)


def test_stratified_split_is_seeded_and_keeps_every_class():
    labels = np.repeat(np.arange(-3, 4), [20, 14, 20, 12, 25, 25, 29])
    tr, va = D.stratified_split(labels, 0.2, seed=3)
    assert set(tr).isdisjoint(va) and len(tr) + len(va) == len(labels)
    assert set(labels[va]) == set(range(-3, 4))
    for c in range(-3, 4):
        assert abs((labels[va] == c).sum() - 0.2 * (labels == c).sum()) <= 1
    tr2, va2 = D.stratified_split(labels, 0.2, seed=3)
    assert np.array_equal(va, va2)
    _, va3 = D.stratified_split(labels, 0.2, seed=4)
    assert not np.array_equal(va, va3)


def test_published_sets(published_data):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the labelled sets have no NaN
        ds = D.load_folders([published_data / "train_valid_set", published_data / "offset_sweep"])
    assert len(ds) == 145 + 360 - 33
    assert len(ds.duplicates) == 33
    assert ds.series.shape[1:] == (66, 3)
    assert np.isfinite(ds.series).all()
    assert set(ds.labels.tolist()) == set(range(-3, 4))


def test_published_unlabelled_nan_sample(published_data):
    with pytest.warns(D.RepairWarning, match="240307-86.txt"):
        values = D.load_series_file(published_data / "unlabeled" / "240307-86.txt")
    assert np.isfinite(values).all() and values.shape == (66, 3)


def test_the_samples_after_the_window_are_kept_as_its_tail(tmp_path):
    # A 70-sample file: 4 real samples after T = 66, then its last sample held (as padding).
    long_rows, short_rows = _rows(70), _rows(60, 1.0)
    folder = _folder(tmp_path, {"a.txt": _series_text(long_rows), "b.txt":
                                _series_text(short_rows)}, ["a.txt 1", "b.txt 0"])
    ds = D.load_folder(folder)
    assert ds.tail.shape == (2, D.TAIL_SAMPLES, 3) and ds.tail.dtype == np.float32
    np.testing.assert_allclose(ds.tail[0, :4], np.array(long_rows)[66:], rtol=1e-6)
    np.testing.assert_allclose(ds.tail[0, 4:], np.repeat([long_rows[-1]], D.TAIL_SAMPLES - 4, 0),
                               rtol=1e-6)
    np.testing.assert_allclose(ds.tail[1], np.repeat([short_rows[-1]], D.TAIL_SAMPLES, 0),
                               rtol=1e-6)
    # subsets and joins carry it row for row; normalisation applies to it as to the window
    np.testing.assert_array_equal(ds.subset([1]).tail, ds.tail[1:])
    both = D.concat(ds.subset([1]), ds.subset([0]))
    np.testing.assert_array_equal(both.tail, ds.tail[[1, 0]])
    norm = D.load_folder(folder, normalize=([1.0, 2.0, 3.0], [2.0, 2.0, 2.0]))
    np.testing.assert_allclose(norm.tail, (ds.tail - [1.0, 2.0, 3.0]) / 2.0, rtol=1e-6)
    # a Dataset built without one has an empty tail; joining it keeps the shorter
    bare = D.Dataset(series=ds.series, labels=ds.labels, files=ds.files, lengths=ds.lengths,
                     padded=ds.padded)
    assert bare.tail.shape == (2, 0, 3)
    assert D.concat(ds, bare).tail.shape == (4, 0, 3)


def test_a_series_under_half_of_t_says_the_floor_comes_from_t(tmp_path):
    """With perception.length = 200, the published 70-sample strokes were 'need at least 100',
    naming the file but not the cause."""
    (tmp_path / "a.txt").write_text("1 2 3\n" * 70)
    (tmp_path / "index.txt").write_text("a.txt 0\n")
    with pytest.raises(D.DataError, match=r"a\.txt: 70 samples, need at least 100 .*the floor "
                                          r"is half the series length T = 200"):
        D.load_folders(tmp_path, 200)
    with pytest.raises(D.DataError, match=r"need at least 80 \(listed in [^;]*$"):
        D.load_folders(tmp_path, 200, min_length=80)  # a floor the caller set: as it is


def test_a_series_over_twice_t_is_refused_naming_file_length_and_t(tmp_path):
    """A bank of 90 Hz twin series (133-137 samples) was read by its first 66 samples, the rest
    before contact: 80/100 false stops in a bank study without a word."""
    (tmp_path / "a.txt").write_text("1 2 3\n" * 132)  # 2T: the ceiling itself is accepted
    (tmp_path / "index.txt").write_text("a.txt 0\n")
    assert D.load_folders(tmp_path, 66).lengths.tolist() == [132]
    (tmp_path / "a.txt").write_text("1 2 3\n" * 133)
    with pytest.raises(D.DataError, match=r"a\.txt: 133 samples, at most 132 accepted \(the "
                                          r"ceiling is twice the series length T = 66.*listed "
                                          r"in .*index\.txt:1"):
        D.load_folders(tmp_path, 66)
    assert D.load_folders(tmp_path, 67).lengths.tolist() == [133]
    with pytest.raises(D.DataError, match=r"at most 100 accepted \(listed in [^;]*$"):
        D.load_folders(tmp_path, 66, max_length=100)  # a ceiling the caller set: as it is
    (tmp_path / "index.txt").unlink()  # unlabelled folders too (perception train --unlabeled)
    with pytest.raises(D.DataError, match=r"a\.txt: 133 samples, at most 132"):
        D.load_folders(tmp_path, 66, labelled=False)


def test_the_published_sets_load_under_the_ceiling(published_data):
    root = published_data
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", D.RepairWarning)
        for name in ("train_valid_set", "offset_sweep"):
            assert D.load_folder(root / name, 66).lengths.max() <= 75
        assert len(D.load_folder(root / "unlabeled", 66, labelled=False)) > 1000


def test_a_huge_or_sparse_file_is_refused_before_it_is_read(tmp_path):
    """An empty sparse 300 MB series file took 5.6 GB to read and ended in a 1.26 GB error
    line (its NUL line echoed whole)."""
    import os

    (tmp_path / "s.txt").write_bytes(b"")
    os.truncate(tmp_path / "s.txt", 50 * 2**20)  # (sparse: no disk)
    (tmp_path / "index.txt").write_text("s.txt 0\n")
    with pytest.raises(D.DataError, match=r"s\.txt: 52428800 bytes \(50\.0 MiB\), over the "
                                          r"4194304 bytes \(4\.0 MiB\) cap for a series file "
                                          r"\(MAX_SERIES_BYTES") as e:
        D.load_folder(tmp_path)
    assert len(str(e.value)) < 400
    os.truncate(tmp_path / "s.txt", 0)
    os.truncate(tmp_path / "index.txt", D.MAX_INDEX_BYTES + 1)
    with pytest.raises(D.DataError, match=r"index\.txt: \d+ bytes .* cap for an index\.txt"):
        D.load_folder(tmp_path)
    # Under the cap, a quoted line or token is cut short (a 1 MB NUL line).
    (tmp_path / "index.txt").write_text("s.txt 0\n")
    (tmp_path / "s.txt").write_bytes(b"\0" * 2**20 + b"\n")
    with pytest.raises(D.DataError, match=r"s\.txt:1: expected 3 columns `x y z`, got 1: "
                                          r"'(\\x00){4}\\x0\.\.\. \(4194306 characters\)") as e:
        D.load_folder(tmp_path)
    assert len(str(e.value)) < 400
    (tmp_path / "s.txt").write_text("1 2 " + "9" * 10**6 + "x\n")
    with pytest.raises(D.DataError, match=r"s\.txt:1: not a number: '9{19}\.\.\. \(1000003 "
                                          r"characters\)") as e:
        D.load_folder(tmp_path)
    assert len(str(e.value)) < 400
    (tmp_path / "index.txt").write_text("s.txt " + "7" * 10**6 + "z\n")
    with pytest.raises(D.DataError, match=r"index\.txt:1: label '7{19}\.\.\. ") as e:
        D.load_folder(tmp_path)
    assert len(str(e.value)) < 400


def test_a_fifo_is_refused_not_read(tmp_path):
    """A FIFO among the series hung the unlabelled loader for ever (its read blocks), one named
    offsets.csv hung is_twin_dataset, and a listed one was "not found"."""
    import signal

    class Hung(Exception):  # (no OSError: the old reader took a TimeoutError for its own)
        pass

    def hung(*_):
        raise Hung("blocked on a FIFO")

    signal.signal(signal.SIGALRM, hung)
    signal.alarm(30)  # (an open that blocks ends the test, not the run)
    try:
        _fifo_checks(tmp_path)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, signal.SIG_DFL)


def _fifo_checks(tmp_path):
    import os

    os.mkfifo(tmp_path / "p.txt")
    with pytest.raises(D.DataError, match=r"p\.txt: not a regular file \(a FIFO\)"):
        D.load_folders(tmp_path, labelled=False)
    (tmp_path / "index.txt").write_text("p.txt 0\n")
    with pytest.raises(D.DataError, match=r"index\.txt:1: series file p\.txt in .* is not a "
                                          r"regular file \(a FIFO\)"):
        D.load_folder(tmp_path)
    os.mkfifo(tmp_path / "offsets.csv")
    assert not D.is_twin_dataset(tmp_path)
    (tmp_path / "index.txt").unlink()
    os.mkfifo(tmp_path / "index.txt")
    with pytest.raises(D.DataError, match=r"index\.txt: not a regular file \(a FIFO\)"):
        D.load_folders(tmp_path, labelled=None)


def test_regular_file_stat_refuses_what_is_no_regular_file_unopened(tmp_path):
    """The one stat-before-open check (series, index, model folder, config, scenario, ready
    and counts files): the stat of a regular file; None where nothing is there; FileProblem
    naming the kind (never opened: a FIFO's open blocks) or what the system says."""
    import os

    (tmp_path / "f.txt").write_text("1 2 3\n")
    assert D.regular_file_stat(tmp_path / "f.txt").st_size == 6
    assert D.regular_file_stat(tmp_path / "missing.txt") is None
    (tmp_path / "dangling").symlink_to(tmp_path / "gone")
    assert D.regular_file_stat(tmp_path / "dangling") is None
    os.mkfifo(tmp_path / "p")
    for name, kind, folder in (("p", "a FIFO", False), ("", "a folder", True)):
        with pytest.raises(D.FileProblem) as e:
            D.regular_file_stat(tmp_path / name)
        assert e.value.text == str(e.value) == f"not a regular file ({kind})"
        assert e.value.mode is not None and e.value.is_folder is folder
    (tmp_path / "loop").symlink_to(tmp_path / "loop")
    with pytest.raises(D.FileProblem) as e:
        D.regular_file_stat(tmp_path / "loop")
    assert e.value.text == "Too many levels of symbolic links" and e.value.mode is None
    assert not e.value.is_folder
    under_file = tmp_path / "f.txt" / "x"  # (NotADirectoryError: "missing" where asked)
    with pytest.raises(D.FileProblem, match="Not a directory"):
        D.regular_file_stat(under_file)
    assert D.regular_file_stat(under_file, missing=(FileNotFoundError,
                                                    NotADirectoryError)) is None
    with pytest.raises(ValueError, match="embedded null byte") as e:  # (for the caller to word)
        D.regular_file_stat(tmp_path / "a\0b")
    assert not isinstance(e.value, D.FileProblem)


def test_a_labelled_folder_of_symlinks_out_of_it_loads(tmp_path):
    """A folder of symlinks to series elsewhere (a subset of data one may not copy) plus its own
    index.txt was refused, "file name '240624-107.txt' must be inside the folder", while the
    same links unlabelled loaded: the folder's symlinks are the user's, followed wherever they
    lead (a file, or a sub-folder), labelled or not. `..` and absolute names stay refused."""
    outside = tmp_path / "outside"
    (outside / "deep").mkdir(parents=True)
    (outside / "a.txt").write_text("1 2 3\n" * 70)
    (outside / "deep" / "b.txt").write_text("4 5 6\n" * 60)
    folder = tmp_path / "sub"
    folder.mkdir()
    (folder / "a.txt").symlink_to(outside / "a.txt")
    (folder / "d").symlink_to(outside / "deep")
    (folder / "index.txt").write_text("a.txt 1\nd/b.txt -2\n")
    data = D.load_folder(folder)
    assert data.lengths.tolist() == [70, 60] and data.labels.tolist() == [1, -2]
    assert [label for _, label in D.read_labelled_folder(folder)] == [1, -2]  # emulator, bank
    (tmp_path / "link").symlink_to(folder)  # the folder itself a symlink
    assert D.load_folder(tmp_path / "link").lengths.tolist() == [70, 60]
    (folder / "index.txt").unlink()
    assert D.load_folders(folder, labelled=False).lengths.tolist() == [70]  # (*.txt only)
    for name in ("../outside/a.txt", "d/../a.txt", str(outside / "a.txt")):
        (folder / "index.txt").write_text(f"{name} 0\n")
        with pytest.raises(D.DataError, match=r"index\.txt:1: file name .* must be inside the "
                                              r"folder"):
            D.load_folder(folder)


def test_a_symlinked_subset_of_the_published_set_loads(tmp_path, published_data):
    """The reviewer's case: links into train_valid_set and a copy of (part of) its index."""
    source = published_data / "train_valid_set"
    lines = [line for line in (source / "index.txt").read_text().splitlines()
             if line.strip()][:5]
    sub = tmp_path / "sub"
    sub.mkdir()
    for line in lines:
        (sub / line.split()[0]).symlink_to(source / line.split()[0])
    (sub / "index.txt").write_text("\n".join(lines) + "\n")
    data = D.load_folder(sub)
    assert data.labels.tolist() == [int(line.split()[1]) for line in lines]
    whole = D.load_folder(source)
    assert data.hashes == [whole.hashes[whole.files.index(str(source / line.split()[0]))]
                           for line in lines]  # the linked files' own series


def test_a_long_bad_token_is_refused_in_linear_time():
    """`[0-9]+\\.?[0-9]*` split a run of digits in every way before refusing its bad end: a
    30,000-digit token took 20 s, one line of a 4 MiB series file days."""
    import time

    start = time.perf_counter()
    with pytest.raises(ValueError, match="not a number"):
        D.parse_number("9" * 20_000 + "x")  # 9 s before, under 1 ms now
    assert time.perf_counter() - start < 1.0
    assert D.parse_number("12.") == 12.0 and D.parse_number("-.5e1") == -5.0


def test_blocked_kfold_cuts_each_run_of_one_session_and_label_by_the_fixed_rule():
    """`perception train --cv-blocks`: series sorted by (session, file number), cut into runs of
    one session and one label (r = 0, 1, ...); series j of run r of length L goes to fold
    (j * K // L + r) % K. Names that do not parse: session = folder, number = dataset order."""
    files = ["a/240601-3.txt", "a/240601-1.txt", "a/240601-2.txt", "a/240601-4.txt",
             "a/240601-5.txt", "b/240602-10.txt", "b/240602-2.txt", "c/x.txt", "c/y.txt",
             "c/z.txt"]
    labels = [1, 1, 1, -1, -1, 1, 1, 0, 0, 2]
    # Sorted: 240601 (-1, -2, -3: run 0, label 1; -4, -5: run 1, label -1), 240602 (-2 before
    # -10: run 2), c (x, y: run 3, label 0; z: run 4, label 2).
    # K = 2: run 0 (L 3) -> 0, 0, 1; run 1 -> 1, 0; run 2 -> 0, 1; run 3 -> 1, 0; run 4 -> 0.
    folds = D.blocked_kfold(files, labels, 2)
    assert [va.tolist() for _, va in folds] == [[1, 2, 4, 6, 8, 9], [0, 3, 5, 7]]
    # K = 3: run 0 -> 0, 1, 2; run 1 -> 1, 2; run 2 -> 2, 0; run 3 -> 0, 1; run 4 -> 1.
    folds = D.blocked_kfold(files, labels, 3)
    assert [va.tolist() for _, va in folds] == [[1, 5, 7], [2, 3, 8, 9], [0, 4, 6]]
    for tr, va in folds:  # the same (train_idx, valid_idx) form as stratified_kfold
        assert sorted(tr.tolist() + va.tolist()) == list(range(len(files)))
        assert tr.dtype == va.dtype == np.int64


def test_blocked_kfold_refuses_an_empty_fold():
    # Runs of 2, 1, 1 series over 4 folds: folds 0, 2 (run 0), 1 (run 1), 2 (run 2); 3 empty.
    files = ["a/240601-1.txt", "a/240601-2.txt", "a/240601-3.txt", "a/240601-4.txt"]
    with pytest.raises(ValueError, match=r"blocked 4-fold split: fold\(s\) 3 would hold no "
                                         r"series \(4 series in 3 run\(s\)"):
        D.blocked_kfold(files, [1, 1, 2, 3], 4)
    with pytest.raises(ValueError, match="3 series cannot fill 4 folds"):
        D.blocked_kfold(files[:3], [1, 1, 2], 4)
    with pytest.raises(ValueError, match="folds must be >= 2"):
        D.blocked_kfold(files, [1, 1, 2, 3], 1)


def test_a_long_series_is_read_from_its_start_and_its_tail_follows(tmp_path):
    """The policy truncates a longer series to its *first* T samples and keeps the next
    TAIL_SAMPLES as its tail: a 100-sample file at T = 66 is read as rows 0..65, tail 66..81
    (never the last T + TAIL_SAMPLES samples)."""
    rows = np.arange(100 * 3, dtype=float).reshape(100, 3)
    D.write_folder(tmp_path / "w", [rows], [0])
    ds = D.load_folder(tmp_path / "w", 66)
    assert ds.lengths.tolist() == [100] and ds.padded.tolist() == [False]
    np.testing.assert_array_equal(ds.series[0], rows[:66])
    np.testing.assert_array_equal(ds.tail[0], rows[66:66 + D.TAIL_SAMPLES])


def test_length_edges_exactly_t_is_not_padded_and_half_t_loads(tmp_path):
    """Padding is for a series *shorter* than T: one of exactly T samples is not flagged,
    one of T - 1 is; the floor min_length = T/2 (33 at T = 66) is itself accepted."""
    D.write_folder(tmp_path / "w", [np.ones((66, 3)), np.full((65, 3), 2.0),
                                    np.full((70, 3), 3.0)], [0, 1, 2])
    ds = D.load_folder(tmp_path / "w", 66)
    assert ds.lengths.tolist() == [66, 65, 70]
    assert ds.padded.tolist() == [False, True, False]
    D.write_folder(tmp_path / "h", [np.ones((33, 3))], [0])
    half = D.load_folder(tmp_path / "h", 66)
    assert half.lengths.tolist() == [33] and half.padded.tolist() == [True]


def test_a_nan_after_the_window_does_not_count_in_the_windows_limit(tmp_path):
    """The window's 10 % limit counts the bad samples among the first T (indices 0..T-1):
    6 NaN lines in the first 66 (9.1 %) plus one at index 66 (the first sample after the
    window) load, 7 repaired; a seventh inside the window (7 of 66 > 10 %) is refused."""
    rows = np.arange(80 * 3, dtype=float).reshape(80, 3)

    def write(bad, name):
        folder = tmp_path / name
        folder.mkdir()
        lines = ["NaN NaN NaN" if i in bad else " ".join(f"{v:g}" for v in r)
                 for i, r in enumerate(rows)]
        (folder / "a.txt").write_text("\n".join(lines) + "\n")
        (folder / "index.txt").write_text("a.txt 0\n")
        return folder

    inside = [10, 20, 30, 40, 50, 60]
    ds = D.load_folder(write(inside + [66], "ok"), 66, warn=False)
    assert ds.repaired_nan == 7
    with pytest.raises(D.DataError, match=r"a\.txt:6: 7 of the first 66 samples"):
        D.load_folder(write([5] + inside, "bad"), 66, warn=False)


def test_a_range_warning_beyond_plausible_counts_only(tmp_path):
    """PLAUSIBLE_COUNTS is 10,000: a series reaching 2e4 counts warns (RangeWarning naming
    the file), one peaking at 9e3 does not."""
    D.write_folder(tmp_path / "hi", [np.full((66, 3), 2e4)], [0])
    D.write_folder(tmp_path / "ok", [np.full((66, 3), 9e3)], [0])
    with pytest.warns(D.RangeWarning, match=r"00000\.txt: samples up to 2e\+04 counts"):
        D.load_folder(tmp_path / "hi", 66)
    with warnings.catch_warnings():
        warnings.simplefilter("error", D.RangeWarning)
        D.load_folder(tmp_path / "ok", 66)


def test_stratified_split_keeps_one_of_each_class_for_training():
    """At a validation fraction of 0.9 a class of two would round to both held out; one
    stays in training (and one is held out, as for every class of two or more)."""
    labels = np.array([0, 0, 1, 1, 1, 1, 1, 1, 1, 1])
    for seed in range(3):
        tr, va = D.stratified_split(labels, 0.9, seed=seed)
        assert sorted(set(labels[tr].tolist())) == [0, 1]
        assert (labels[tr] == 0).sum() == 1 and (labels[va] == 0).sum() == 1
        assert sorted(tr.tolist() + va.tolist()) == list(range(10))


@pytest.mark.parametrize("label, shown", [(1.5, "1.5"), (-4, "-4"), (4, "4")])
def test_write_folder_refuses_a_label_outside_the_integers_minus_n_to_n(tmp_path, label,
                                                                          shown):
    """Labels are ints in -n..n (n = 3): 1.5 is no integer (an integral float such as 2.0
    is taken as 2), -4 and 4 lie outside."""
    with pytest.raises(ValueError, match=rf"label {shown} is not an integer in -3\.\.3"):
        D.write_folder(tmp_path / "w", [np.ones((66, 3))], [label])
    assert not (tmp_path / "w" / "index.txt").exists()
    D.write_folder(tmp_path / "ok", [np.ones((66, 3))], [2.0])
    assert D.load_folder(tmp_path / "ok").labels.tolist() == [2]


def test_an_unlabelled_folder_is_read_in_file_name_order(tmp_path):
    """An unlabelled folder has no index to order it: its series come in file-name order
    (the same order whatever order the file system lists them in)."""
    folder = tmp_path / "u"
    folder.mkdir()
    for i, name in enumerate(["s2.txt", "s0.txt", "s1.txt"]):
        (folder / name).write_text(f"{i} {i} {i}\n" * 66)
    ds = D.load_folder(folder, 66, labelled=False)
    assert [f.rsplit("/", 1)[-1] for f in ds.files] == ["s0.txt", "s1.txt", "s2.txt"]
    assert ds.series[:, 0, 0].tolist() == [1.0, 2.0, 0.0]


def test_class_counts_has_an_entry_for_every_status_even_absent_ones():
    """class_counts: series per status -n..n, 2n + 1 entries, a status with none (here +2
    and +3, the top ones) counted 0."""
    ds = D.Dataset(series=np.zeros((3, 66, 3), np.float32), labels=np.array([-3, 0, 1]),
                   files=["a", "b", "c"], lengths=np.full(3, 66), padded=np.zeros(3, bool))
    assert ds.class_counts().tolist() == [1, 0, 0, 1, 1, 0, 0]


def test_old_mac_cr_line_endings_are_lines(tmp_path):
    """The policy accepts CR-only line endings as well as LF and CRLF, in a series file and
    in index.txt alike."""
    rows = _rows(70)
    folder = _folder(tmp_path, {"a.txt": _series_text(rows, "\r")}, ["a.txt 2", "# c"], "\r")
    ds = D.load_folder(folder)
    assert ds.labels.tolist() == [2] and ds.lengths.tolist() == [70]
    np.testing.assert_allclose(ds.series[0], np.array(rows)[:66], rtol=1e-6)


def test_a_missing_file_error_hides_what_was_being_handled(tmp_path):
    """A missing file's error raised while another exception is handled (a caller's fallback)
    shows no "During handling of the above exception" chain, as when it was raised in the
    stat's own handler."""
    from perception.tcn import TcnConfig
    from reliability.memory import read_counts_text

    calls = [lambda: D.read_regular_file(tmp_path / "gone.txt"),
             lambda: TcnConfig.load(tmp_path / "config.json"),
             lambda: read_counts_text(tmp_path / "counts.json")]
    (tmp_path / "lab").mkdir()
    (tmp_path / "lab" / "index.txt").write_text("gone.txt 0\n")
    calls.append(lambda: D.read_index(tmp_path / "lab"))
    for call in calls:
        try:
            try:
                raise KeyError("the caller's own")
            except KeyError:
                call()
        except (OSError, ValueError) as e:
            assert "not found" in str(e) and e.__suppress_context__, e
        else:
            raise AssertionError("no error")

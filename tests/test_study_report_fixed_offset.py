"""The report of a study from one fixed offset: its false-stop-vs-offset figure gets the exact
analysis at that offset (the status the trials start in), and the title names the offset, not
a bin width (it drew empty axes titled "bins 1 mm")."""

import json

import pytest

from studies import figures
from twin.cli import main


def _study(tmp_path, capsys, monkeypatch, offset):
    calls = []
    original = figures.false_stop_vs_offset

    def spy(by_offset, steps, region_edges, path, title):
        calls.append((by_offset, steps, region_edges, title))
        return original(by_offset, steps, region_edges, path, title)

    monkeypatch.setattr(figures, "false_stop_vs_offset", spy)
    out = tmp_path / "study"
    rc = main(["study", "--quiet", "--perception", "matrix", "--trials", "20",
               "--offset-range", str(offset), str(offset), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    (call,) = calls
    return call, json.loads((out / "summary.json").read_text())


@pytest.mark.parametrize("where", ["inside R1", "on M's right edge"])
def test_a_fixed_offset_study_plots_the_analysis_of_its_status(where, tmp_path, capsys,
                                                                 monkeypatch):
    from twin.scenario import LoadScenario

    r = LoadScenario().regions
    # (an edge belongs to M: edges are insertable; summary.status_weights' rule)
    offset, status = (0.6, 1) if where == "inside R1" else (r.edges_mm[1], 0)
    (by_offset, steps, _, title), summary = _study(tmp_path, capsys, monkeypatch, offset)
    assert f"one fixed offset {offset:g} mm" in title and "bins" not in title
    for v, v_steps in steps.items():
        p = summary["analysis"][v]["model"]["per_status"][status + r.n]["p_false_stop"]
        assert v_steps == [(offset, offset, pytest.approx(p))]
        assert by_offset[v]["n"].tolist() == [20]

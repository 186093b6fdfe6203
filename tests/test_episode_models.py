"""Which perception model perceives which strokes, and the memory's matrix that goes with it."""

import warnings
from pathlib import Path

import pytest

from perception.selection import MatrixFallbackWarning, model_dir_for, with_model_matrix
from twin.scenario import LoadScenario

PKG = Path(__file__).resolve().parents[1] / "perception"


def test_real_domain_uses_the_real_data_model():
    assert Path(model_dir_for(LoadScenario(), "real")) == PKG / "default_model"


def test_twin_domain_uses_the_twin_model_when_shipped():
    expected = (PKG / "twin_model" if (PKG / "twin_model/model.safetensors").is_file()
                else PKG / "default_model")
    assert Path(model_dir_for(LoadScenario(), "twin")) == expected


def test_explicit_model_dir_wins_for_both_domains(tmp_path):
    s = LoadScenario(data=f"perception: {{model_dir: {tmp_path}}}")
    assert model_dir_for(s, "twin") == str(tmp_path) == model_dir_for(s, "real")


def test_unknown_domain_is_refused():
    with pytest.raises(ValueError, match="domain"):
        model_dir_for(LoadScenario(), "lab")


def test_memory_uses_the_models_export_unless_the_scenario_names_counts(tmp_path):
    (tmp_path / "perception_matrix.json").write_text("{}")
    s = with_model_matrix(LoadScenario(), str(tmp_path))
    assert s.memory.counts_file == str(tmp_path / "perception_matrix.json")
    named = LoadScenario(data="memory: {counts_file: mine.json}")
    assert with_model_matrix(named, str(tmp_path)).memory.counts_file == "mine.json"
    empty = tmp_path / "none"
    empty.mkdir()
    # No export: the study's counts stay, and the fallback is said (it describes another
    # network: a memory trusting it stopped falsely 2 of 2 times on a 3-epoch model).
    with pytest.warns(MatrixFallbackWarning, match=r"none has no perception_matrix\.json: the "
                                                   r"memory uses the study's published Table 2"):
        assert with_model_matrix(LoadScenario(), str(empty)).memory.counts_file == ""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert with_model_matrix(named, str(empty)).memory.counts_file == "mine.json"

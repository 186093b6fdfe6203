"""The physics tier end to end, and the Ray backend against the process pool."""

import importlib.util
import sqlite3

import pytest

from twin.cli import main


@pytest.fixture(scope="module")
def random_model(tmp_path_factory):
    import torch

    from perception.model import save_tcn
    from perception.tcn import Tcn, TcnConfig

    torch.manual_seed(0)
    return save_tcn(Tcn(TcnConfig()), tmp_path_factory.mktemp("model"))


@pytest.mark.slow
def test_physics_tier_runs_run_episode(tmp_path, random_model, capsys):
    from reliability.records import OUTCOMES

    out = tmp_path / "p"
    rc = main(["study", "--quiet", "--trials", "1", "--workers", "1", "--model",
               str(random_model), "--out", str(out), "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    con = sqlite3.connect(out / "study.sqlite")
    rows = con.execute("SELECT variant, outcome, insertions FROM trials ORDER BY variant"
                       ).fetchall()
    assert [r[0] for r in rows] == ["with_memory", "without_memory"]
    assert all(r[1] in OUTCOMES and 1 <= r[2] <= 10 for r in rows)
    n_it = con.execute("SELECT COUNT(*) FROM iterations").fetchone()[0]
    assert n_it == sum(r[2] for r in rows)
    assert (out / "report.html").is_file()


@pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                    reason="ray is not installed (the optional `cluster` extra)")
def test_ray_backend_equals_process_pool(tmp_path, capsys):
    def rows(out):
        con = sqlite3.connect(out / "study.sqlite")
        return (con.execute("SELECT * FROM trials ORDER BY variant, trial").fetchall(),
                con.execute("SELECT * FROM iterations ORDER BY variant, trial, iteration"
                            ).fetchall())

    base = ["study", "--quiet", "--perception", "matrix", "--trials", "2000", "--unit-size",
            "250", "--workers", "2"]
    assert main(base + ["--out", str(tmp_path / "pool")]) == 0
    assert main(base + ["--backend", "ray", "--out", str(tmp_path / "ray")]) == 0
    capsys.readouterr()
    assert rows(tmp_path / "pool") == rows(tmp_path / "ray")


def test_bench_study_reports_figures(tmp_path):
    from studies.bench.study import main as bench

    fig = bench(["--trials", "2000", "--bank-trials", "300", "--parallel-trials", "1000",
                 "--physics-trials", "0", "--no-bank"])
    assert fig["matrix_eps"] > 0 and fig["matrix_study_eps"] > 0
    assert fig["parallel_speedup_2w"] > 0 and fig["parallel_tier"] == "matrix tier"
    assert fig["machine_speedup_2_processes"] > 0
    assert "bank_eps_cached" not in fig  # --no-bank: skipped, said so


def test_bench_study_times_the_setup_the_study_runs(tmp_path):
    """The physics timing takes `ffc-twin study`'s model (the twin model) and p(z|s) (that
    model's export, where one z = 0 can stop), not the study's Table counts."""
    from perception.selection import model_dir_for, model_matrix
    from studies.bench.study import _as_the_study_runs
    from twin.scenario import LoadScenario

    spec = _as_the_study_runs("physics", "", trials=2, unit_size=1)
    twin = model_dir_for(LoadScenario(), "twin")
    exported, why = model_matrix(twin)
    assert exported is not None, why
    assert spec.model_dir == twin
    assert str(exported) in spec.scenario_yaml  # memory.counts_file
    # The bank tier with the shipped default model ("" = the default, as the study takes it).
    from perception.model import default_model_dir

    bank = _as_the_study_runs("bank", "", trials=2, unit_size=1, bank_dir=str(tmp_path),
                              bank_cache=True)
    exported, why = model_matrix(str(default_model_dir()))
    assert exported is not None, why
    assert bank.model_dir == "" and str(exported) in bank.scenario_yaml

"""`ffc-twin bench study`: throughput of the study tiers and parallel efficiency.

Figures (printed, and returned as a dict; nothing is asserted):
- `matrix_eps`: matrix-tier episodes/s on one core (both variants, the tier alone), and
  `matrix_study_eps` through the whole runner (store writes included);
- `bank_eps_cached` / `bank_eps_uncached`: bank-tier episodes/s on one core *including* TCN
  inference — cached = the bank classified once (the default), uncached = the TCN run on every
  stroke's series, batched across live episodes;
- `parallel_speedup_2w`: wall(1 worker) / wall(2 workers) of the same study through the runner
  (bank tier uncached when a bank is available — compute-bound; else the matrix tier);
- `physics_wall_s`, `physics_s_per_episode`, `physics_100x2_estimate_s`: a small physics study
  (2 workers; `--physics-trials`, 0 to skip).

A given `--model` and the bank (given or the default) are loaded before any timing: one that
cannot serve is refused at once, not after the matrix timings.

`python -m studies.bench.study [--trials N] [--bank DIR] [--model DIR] [--physics-trials N]`.
"""

import contextlib
import os
import tempfile
import time
from pathlib import Path

from studies.bench import bench_parser, run_as_script
from twin.cli_common import count_or_zero, positive_int


def default_bank() -> Path:
    """The published offset_sweep, found as the tests find the published data:
    FFC_TWIN_PUBLISHED, else `../shared/data/published` from the working directory (the
    repository root, as the README runs its examples). It was taken beside this file's
    checkout: an installed package looked in site-packages' parent and skipped the bank tier."""
    root = os.environ.get("FFC_TWIN_PUBLISHED") or str(Path("..", "shared", "data",
                                                             "published"))
    return Path(root) / "offset_sweep"


def _parser(prog=None):
    p = bench_parser("study", prog, description="throughput of the study tiers and parallel "
                     "efficiency (prints figures, asserts nothing)")
    p.add_argument("--trials", type=positive_int, default=100_000,
                   help="matrix-tier episodes per variant (default 100,000)")
    p.add_argument("--bank-trials", type=positive_int, default=20_000,
                   help="bank-tier episodes per variant (default 20,000)")
    p.add_argument("--bank", default=None, metavar="DIR",
                   help="bank folder (published format; default: $FFC_TWIN_PUBLISHED/"
                   "offset_sweep, else ../shared/data/published/offset_sweep from the working "
                   "directory, when there; else the bank tier is skipped)")
    p.add_argument("--no-bank", action="store_true", help="skip the bank tier")
    p.add_argument("--model", default="", metavar="DIR",
                   help="TCN model folder (default: the shipped models as `ffc-twin study` "
                   "takes them, perception/default_model for the bank tier and perception/"
                   "twin_model for the physics one; untrained weights of the same "
                   "architecture if none is shipped — timing only); loaded before any timing, "
                   "and refused when no enabled tier takes it")
    p.add_argument("--parallel-trials", type=positive_int, default=20_000,
                   help="trials per variant of the 1-vs-2-worker comparison (default 20,000)")
    p.add_argument("--parallel-tier", choices=("auto", "bank", "matrix", "physics"),
                   default="auto", help="tier of the 1-vs-2-worker comparison (auto: bank "
                   "uncached when a bank exists, else matrix; physics runs --physics-trials per "
                   "variant, at least 2 so that both workers have one)")
    p.add_argument("--physics-trials", type=count_or_zero, default=2,
                   help="trials per variant of the physics timing (default 2; 0 = skip)")
    return p


def _spec(tier, trials, unit_size, **kw):
    from studies.runner import StudySpec
    from twin.regions import offset_range
    from twin.scenario import DumpScenario, LoadScenario

    sc = LoadScenario()
    for k, v in kw.pop("scenario_overrides", {}).items():
        section, field = k.split(".")
        setattr(getattr(sc, section), field, v)
    y = DumpScenario(sc, "Study")
    return StudySpec(scenario_yaml=y, scenario_name="Study", tier=tier, trials=trials, seed=0,
                     unit_size=unit_size,
                     offset_range_mm=offset_range(sc.regions.edges_mm,
                                                  sc.study.offset_margin_mm), **kw)


def _through_runner(spec, workers):
    from studies.runner import execute
    from studies.store import StudyStore, scenario_hash

    with tempfile.TemporaryDirectory() as d:
        st = StudyStore.open_for(Path(d) / "s", spec.identity(scenario_hash(spec.scenario_yaml)),
                                 spec.scenario_yaml, resume=False)
        t0 = time.perf_counter()
        execute(spec, st, workers=workers)
        wall = time.perf_counter() - t0
        st.close()
    return wall


def _tier_eps(spec):
    from studies import seeds
    from studies.tiers import make_tier

    t0 = time.perf_counter()
    tier = make_tier(spec.as_dict())
    build = time.perf_counter() - t0
    units = seeds.plan_units(spec.seed, spec.trials, spec.unit_size, spec.offset_range_mm)
    t0 = time.perf_counter()
    strokes = 0
    for v in spec.variants:
        for u in units:
            strokes += tier.run_unit(u, v).iterations["trial"].size
    wall = time.perf_counter() - t0
    return tier, build, wall, strokes


def _spin(n):
    x = 0
    for i in range(n):
        x += i * i % 7
    return x


def machine_speedup(n=3_000_000) -> float:
    """Reference: two CPU-bound processes vs one after the other on this machine, now.

    On a shared or loaded machine the runner's speedup cannot beat this; report both.
    """
    import multiprocessing as mp

    serial, parallel = [], []
    with mp.get_context("fork").Pool(2) as pool:
        for _ in range(3):  # best of three each: one slow run on a shared machine skews a ratio
            t0 = time.perf_counter()
            _spin(n)
            _spin(n)
            serial.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            pool.map(_spin, [n, n])
            parallel.append(time.perf_counter() - t0)
    return min(serial) / min(parallel)


def _as_the_study_runs(tier, model_dir, **kw):
    """`_spec` of `tier` with the model and p(z|s) `ffc-twin study` would take: the physics
    tier's default model is the twin model, and the memory reads the model's own export (the
    study's Table counts need more strokes per stop, so the timing would describe longer
    episodes than the study runs)."""
    from perception.model import resolve_model_dir
    from perception.selection import model_dir_for, model_matrix
    from twin.scenario import LoadScenario

    if tier == "physics" and not model_dir:
        model_dir = model_dir_for(LoadScenario(), "twin")
    exported, _ = model_matrix(str(resolve_model_dir(model_dir or None)))
    overrides = {"memory.counts_file": str(exported)} if exported is not None else {}
    return _spec(tier, model_dir=model_dir, scenario_overrides=overrides, **kw)


def _model_dir(requested, tmp):
    from perception.model import default_model_dir

    if requested:
        return requested, "given"
    if (default_model_dir() / "model.safetensors").is_file():
        return "", "shipped default"
    import torch

    from perception.model import save_tcn
    from perception.tcn import Tcn, TcnConfig

    torch.manual_seed(0)
    return str(save_tcn(Tcn(TcnConfig()), Path(tmp) / "untrained")), \
        "untrained weights of the shipped architecture (timing only)"


def _physics_model(requested, tmp):
    """(model_dir, how) of the physics timing: "" = the study's default, the twin model."""
    model_dir, how = _model_dir(requested, tmp)
    if how == "shipped default":
        return "", "the twin model, as `ffc-twin study` takes it"
    return model_dir, how


def _check_model(parser, args, bank_ok):
    """Refuse a --model that no enabled tier takes, or one that does not load, before any
    timing: else it was ignored in silence, or refused only after the matrix timings ran."""
    if not args.model:
        return
    users = []
    if bank_ok:
        users.append("the bank tier")
    if args.parallel_tier == "physics":
        users.append("--parallel-tier physics")
    if args.physics_trials > 0:
        users.append("the physics timing")
    if not users:
        why = ["no bank (" + ("--no-bank" if args.no_bank else f"none at {args.bank}") + ")",
               "--physics-trials 0"]
        parser.error(f"--model {args.model}: no enabled tier takes a model ({', '.join(why)}; "
                     f"--parallel-tier {args.parallel_tier}): leave --model out, or enable a "
                     "tier that classifies strokes")
    from perception.model import ModelError, load_model

    try:
        load_model(args.model)  # (the loader the tiers use: folder, weights, config, maps)
    except ModelError as e:
        parser.error(f"--model {args.model}: {e}")


def _check_bank(parser, args, named: bool):
    """Load the bank as the bank tier will (at the length of the model it takes, with the
    study scenario's regions: `_spec`'s) before any timing: a bank that cannot serve (an empty
    index.txt, a region with no series, unlabelled) was refused only after the matrix timings
    ran (100,000 trials by default)."""
    from perception.model import ModelError, default_model_dir, model_length
    from perception.tcn import TcnConfig
    from studies.bank import Bank, BankError
    from twin.scenario import LoadScenario

    if args.model or (default_model_dir() / "model.safetensors").is_file():
        length = model_length(args.model or None)  # (_check_model loaded a given one)
    else:
        length = TcnConfig().length  # (the untrained stand-in `_model_dir` saves)
    r = LoadScenario().regions
    try:
        Bank(args.bank, length=length, n=r.n, edges_mm=r.edges_mm, width_mm=r.width_mm)
    except (BankError, ModelError, ValueError, OSError) as e:
        what = f"--bank {args.bank}" if named else (f"the default bank {args.bank} (--no-bank "
                                                    "skips it)")
        parser.error(f"{what}: {e}")


def main(argv=None, prog=None) -> dict:
    parser = _parser(prog)
    args = parser.parse_args(argv)
    if args.no_bank and args.bank is not None:
        parser.error("--no-bank and --bank name opposite things")
    named = args.bank is not None  # (a named bank that is missing is refused, not skipped)
    if not named:
        args.bank = "" if args.no_bank else str(default_bank())
    bank_ok = bool(args.bank) and Path(args.bank, "index.txt").is_file()
    if named and not bank_ok:
        from perception.data import folder_not_found

        parser.error(f"--bank {args.bank}: no index.txt there (a labelled folder)"
                     if Path(args.bank).is_dir() else f"--bank {folder_not_found(args.bank)}")
    if args.parallel_tier == "bank" and not bank_ok:
        parser.error("--parallel-tier bank needs a bank (" + ("--no-bank given" if args.no_bank
                     else f"none at the default {args.bank}") + ")")
    _check_model(parser, args, bank_ok)
    if bank_ok:
        _check_bank(parser, args, named)
    from perception.cmd_common import torch_threads

    with _omp_threads_unless_set(), torch_threads(1):  # (the caller's settings back after it)
        return _measure(args, bank_ok)


@contextlib.contextmanager
def _omp_threads_unless_set():
    """OMP_NUM_THREADS=1 for the processes the timings start (one core per worker), unless
    the caller set it; removed again after, so an in-process run (a notebook, the tests) does
    not leave it for the caller's later subprocesses."""
    was_set = "OMP_NUM_THREADS" in os.environ
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        yield
    finally:
        if not was_set:
            os.environ.pop("OMP_NUM_THREADS", None)


def _measure(args, bank_ok: bool) -> dict:
    fig = {}

    spec = _spec("matrix", args.trials, 20_000)
    _, build, wall, strokes = _tier_eps(spec)
    eps = 2 * args.trials / wall
    fig["matrix_eps"] = eps
    print(f"matrix tier: {2 * args.trials} episodes ({strokes} strokes) in {wall:.2f} s on one "
          f"core = {eps:,.0f} episodes/s (tier alone; built in {build:.2f} s)")
    wall = _through_runner(spec, 1)
    fig["matrix_study_eps"] = 2 * args.trials / wall
    print(f"matrix tier through the runner (store writes included, 1 worker): "
          f"{fig['matrix_study_eps']:,.0f} episodes/s")

    with tempfile.TemporaryDirectory() as tmp:
        par_spec = _spec("matrix", args.parallel_trials, 1000)
        par_what = "matrix tier"
        if bank_ok:
            model_dir, how = _model_dir(args.model, tmp)
            print(f"bank: {args.bank}; model: {model_dir or 'shipped default'} ({how})")
            fig["bank_model"] = how
            for cache in (True, False):
                bspec = _as_the_study_runs("bank", model_dir, trials=args.bank_trials,
                                           unit_size=5000, bank_dir=str(args.bank),
                                           bank_cache=cache)
                tier, build, wall, strokes = _tier_eps(bspec)
                key = "bank_eps_cached" if cache else "bank_eps_uncached"
                fig[key] = 2 * args.bank_trials / wall
                print(f"bank tier ({'bank classified once' if cache else 'TCN on every stroke'}"
                      f"): {2 * args.bank_trials} episodes, {strokes} strokes, "
                      f"{tier.perceive.series_classified} series through the TCN in {wall:.2f} s"
                      f" = {fig[key]:,.0f} episodes/s on one core (bank of {len(tier.bank)} "
                      f"loaded in {build:.2f} s)")
            par_spec = _as_the_study_runs("bank", model_dir, trials=args.parallel_trials,
                                          unit_size=1000, bank_dir=str(args.bank),
                                          bank_cache=False)
            par_what = "bank tier, TCN on every stroke"
        else:
            print("bank tier skipped: " + ("--no-bank" if args.no_bank
                                           else f"no bank at {args.bank}"))
        if args.parallel_tier == "matrix" or (args.parallel_tier == "auto" and not bank_ok):
            par_spec, par_what = _spec("matrix", args.parallel_trials, 1000), "matrix tier"
        elif args.parallel_tier == "physics":
            model_dir, how = _physics_model(args.model, tmp)
            par_spec = _as_the_study_runs("physics", model_dir,
                                          trials=max(2, args.physics_trials), unit_size=1)
            par_what = f"physics tier, {how}"
        # Best of two runs each: the first run of a process pays one-time costs (imports, the
        # model and bank loads) that would otherwise land on whichever worker count goes first.
        w1 = min(_through_runner(par_spec, 1) for _ in range(2))
        w2 = min(_through_runner(par_spec, 2) for _ in range(2))
        ref = machine_speedup()
        fig["parallel_speedup_2w"] = w1 / w2
        fig["parallel_tier"] = par_what
        fig["machine_speedup_2_processes"] = ref
        print(f"parallel ({par_what}, {par_spec.trials} trials x 2): 1 worker {w1:.2f} s, "
              f"2 workers {w2:.2f} s, speedup {w1 / w2:.2f}x (CPUs here: {os.cpu_count()}, "
              f"load average {os.getloadavg()[0]:.1f}; two busy loops in parallel give "
              f"{ref:.2f}x on this machine now)")
        if min(w1, w2) < 2.0:
            print("  note: runs under 2 s time start-up more than work; raise --parallel-trials "
                  "for a speedup figure")

        if args.physics_trials > 0:
            model_dir, how = _physics_model(args.model, tmp)
            pspec = _as_the_study_runs("physics", model_dir, trials=args.physics_trials,
                                       unit_size=1)
            wall = _through_runner(pspec, 2)
            n_ep = 2 * args.physics_trials
            fig["physics_wall_s"] = wall
            fig["physics_s_per_episode"] = wall / n_ep
            fig["physics_100x2_estimate_s"] = wall / n_ep * 200
            print(f"physics tier ({how}): {n_ep} episodes with 2 workers in {wall:.1f} s = "
                  f"{wall / n_ep:.1f} s/episode; 100 trials x 2 ≈ {wall / n_ep * 200:.0f} s "
                  f"(episode lengths depend on the model's perception)")
    return fig


if __name__ == "__main__":
    run_as_script("study", main)

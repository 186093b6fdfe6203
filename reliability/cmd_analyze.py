"""`ffc-twin reliability analyze`: exact reliability of Algorithm 1 under a perception matrix.

Enumerates perception sequences (reliability.analysis) and prints, per initial status, P(correct
stop), P(false stop), P(no stop within K) and E[insertions | stop], then their mean over the
initial distribution (uniform over S unless --initial). `--frontier [PREFIX]` sweeps γ and α
for the study's policy and the Bayes-optimal stop and writes PREFIX.csv and PREFIX.png (an
interrupted sweep: the points it finished, to PREFIX.partial.csv). A --counts or --truth-counts
p(z|s) counted on series its model trained on (`in_training_split` > 0 in a `perception
export`; null: unknown) is taken with a `perception.selection.CountsTrainingOverlapWarning`
(`ffc-twin: warning:` on stderr), as `study --perception matrix` warns of it: its figures are
optimistic.
"""

import math
import warnings

from twin.cli_common import (
    CliError,
    add_json_argument,
    add_quiet_argument,
    add_scenario_arguments,
    emit_json,
    out_file_type,
    progress,
    same_file,
)

POLICY_CHOICES = ("with_memory", "without_memory", "bayes_stop")


def refuse_output_onto_inputs(out_option: str, out, inputs) -> None:
    """CliError naming both when output `out` is one of the files the command reads
    (`inputs`: (option, path) pairs, path None = not given): the output written over its own
    input once turned a study store or a counts file into a CSV table, exit 0."""
    for option, path in inputs:
        if path is not None and same_file(out, path):
            raise CliError(f"{out_option} {out} is the same file as {option} {path}: the "
                           "output would replace it; give another file")


def add_policy_arguments(parser):
    """Options shared with `reliability replay`; unset ones take the scenario's memory section."""
    parser.add_argument("--gamma", type=float, default=None, metavar="G",
                        help="target reliability γ in (0, 1) (default: scenario memory.gamma_target)")
    parser.add_argument("--max-iter", type=int, default=None, metavar="K",
                        help="iteration cap K (default: scenario memory.max_iterations)")
    parser.add_argument("--alpha", type=float, default=None, metavar="A",
                        help="additive smoothing of the counts (default: scenario memory.alpha)")
    parser.add_argument("--counts", metavar="FILE", default=None,
                        help="counts file from `perception export` (JSON) or a (2n+1)x(2n+1) CSV of counts "
                             "(default: scenario memory.counts_file, else the study's counts; `replay` "
                             "first takes the p(z|s) stored with a study's or hil run's log)")
    parser.add_argument("--policy", choices=POLICY_CHOICES, default=None,
                        help="with_memory (the study), without_memory (its baseline) or "
                             "bayes_stop (Bayes-optimal stop rule); default with_memory (replay "
                             "of a study's or a `hil run` log: each variant's or "
                             "episode's own policy)")
    parser.add_argument("--sigma", type=float, default=None, metavar="MM",
                        help="lateral actuation error σ in mm (default: scenario "
                             "memory.actuation_sigma_mm); 0 = exact shifts (Eq. 1)")
    parser.add_argument("--boundary", choices=("drop", "clip"), default=None,
                        help="Eq. 1 at the ends of S: drop the mass pushed past ±n (the study) "
                             "or clip it to ±n (default: scenario memory.boundary)")
    add_scenario_arguments(parser)


def add_arguments(parser):
    add_policy_arguments(parser)
    parser.add_argument("--truth-alpha", type=float, default=None, metavar="A",
                        help="smoothing of the counts for the *true* perception model "
                             "(default: the filter's alpha, a self-consistent model)")
    parser.add_argument("--truth-counts", metavar="FILE", default=None,
                        help="counts file of the *true* perception model when it differs from "
                             "the filter's (e.g. `perception export --from-cv sessions`: a new "
                             "recording session, while the filter keeps its --counts); smoothed "
                             "by --truth-alpha (default 0)")
    parser.add_argument("--initial", type=float, nargs="+", default=None, metavar="W",
                        help="initial distribution over -n..n (2n+1 weights; default uniform)")
    parser.add_argument("--prune", type=float, default=None,
                        help="drop branches below this probability (default 1e-15; 1e-10 with "
                             "actuation noise, memory.actuation_sigma_mm > 0: the dropped mass "
                             "is in the table's `pruned` column)")
    parser.add_argument("--frontier", nargs="?", const="results/reliability/frontier",
                        default=None, metavar="PREFIX", type=out_file_type,
                        help="also sweep γ and α of the filter for with_memory and bayes_stop "
                             "(plus the no-memory baseline), against the same truth as the "
                             "table, and write PREFIX.csv and PREFIX.png, neither of them "
                             "an input file (--counts, --truth-counts, --scenario) "
                             "(default PREFIX results/reliability/frontier). Slow where the "
                             "filter is smoothed: each bayes_stop point at α > 0 solves a wide "
                             "perception tree, 20-80 s at α = 0.5 or 1, K = 10, the longer "
                             "the higher γ (1 s at α = 0), so the default sweep takes some 20 "
                             "minutes; --frontier-alphas 0 or a smaller --max-iter is quick. "
                             "A Ctrl-C or SIGTERM mid-sweep writes the points finished to "
                             "PREFIX.partial.csv (PREFIX.csv and PREFIX.png left as they were) "
                             "and names those missing")
    parser.add_argument("--frontier-gammas", type=float, nargs="+", default=None, metavar="G",
                        help="γ values of the sweep (default 0.9 … 1-1e-9)")
    parser.add_argument("--frontier-alphas", type=float, nargs="+", default=None, metavar="A",
                        help="α values of the sweep (default 0 0.5 1)")
    parser.add_argument("--frontier-boundaries", choices=("drop", "clip"), nargs="+",
                        default=None, help="boundary rules of the sweep (default: --boundary)")
    add_json_argument(parser)
    add_quiet_argument(parser)


class Settings:
    """The memory settings of a command: its options over the scenario's memory section."""

    def __init__(self, args, scenario=None, counts_name=None):
        """`scenario`: the memory section to start from (default: the one `args` names);
        `counts_name`: the p(z|s) file to report when its memory reads a temporary copy of it
        (a replay of the text stored with a run)."""
        from reliability import filter as bf
        from reliability import memory as mem
        from twin.cli_common import load_scenario_from_args

        if scenario is None:
            scenario = load_scenario_from_args(args)
        m, r = scenario.memory, scenario.regions
        self.n, self.width_mm, self.edges_mm = r.n, r.width_mm, list(r.edges_mm)
        self.gamma = m.gamma_target if args.gamma is None else args.gamma
        self.max_iter = m.max_iterations if args.max_iter is None else args.max_iter
        self.alpha = m.alpha if args.alpha is None else args.alpha
        self.counts_file = m.counts_file if args.counts is None else args.counts
        self.counts_name = counts_name if args.counts is None else None
        self.sigma = m.actuation_sigma_mm if args.sigma is None else args.sigma
        self.policy_name = args.policy or "with_memory"
        self.boundary = m.boundary if args.boundary is None else args.boundary
        if self.boundary not in bf.BOUNDARIES:
            raise CliError(f"memory.boundary = {self.boundary!r} must be one of {bf.BOUNDARIES}")
        if not (math.isfinite(self.gamma) and 0.0 < self.gamma < 1.0):
            raise CliError(f"--gamma {self.gamma!r}: the target reliability must lie in (0, 1)")
        if self.max_iter < 1:
            raise CliError(f"--max-iter {self.max_iter}: the iteration cap must be >= 1")
        if not (math.isfinite(self.alpha) and self.alpha >= 0):
            raise CliError(f"--alpha {self.alpha!r}: the smoothing must be a number >= 0")
        if not (math.isfinite(self.sigma) and self.sigma >= 0):
            raise CliError(f"--sigma {self.sigma!r}: the actuation error must be >= 0 mm")
        from twin.regions import offset_range

        lo, hi = offset_range(self.edges_mm, self.n * self.width_mm)  # the statuses -n..n
        span = hi - lo
        if self.sigma > span:
            raise CliError(f"--sigma {self.sigma:g}: more than the workspace width {span:.4g} mm "
                           "(P_R - P_L + 2n·δ): a move that lands anywhere is no action")
        try:
            if self.counts_file:
                kind, self.counts = mem.load_counts_file(self.counts_file, self.n)
                if kind != "counts":
                    self.counts = None
                self.matrix = mem.matrix_from_file(self.counts_file, self.alpha, self.n)
            else:
                if self.n != 3:
                    raise bf.FilterError(f"regions.n = {self.n} but the study's counts are 7x7: "
                                         "give --counts")
                self.counts = bf.STUDY_COUNTS
                self.matrix = bf.matrix_from_counts(self.counts, self.alpha)
        except bf.FilterError as e:
            raise CliError(str(e)) from None
        self.kernel = self.truth_kernel = None
        if self.sigma > 0:
            self.kernel = bf.transition_kernel(self.n, self.width_mm, self.sigma, self.edges_mm,
                                               clip=self.boundary == "clip")
            self.truth_kernel = bf.transition_kernel(self.n, self.width_mm, self.sigma,
                                                     self.edges_mm, clip=True)

    def training_overlap_note(self, drawn: bool = False) -> str:
        """`perception.selection.training_overlap_note` of the counts file this memory reads
        ('' for the study's counts, and for a temporary copy of a p(z|s) text stored with a
        run, `counts_name`: the run was warned of its file as it ran). `drawn`: the
        perceptions are drawn from it too (analyze without --truth-counts)."""
        if not self.counts_file or self.counts_name is not None:
            return ""
        from perception.selection import training_overlap_note

        return training_overlap_note(self.counts_file, drawn=drawn)

    def policy(self, name=None, **overrides):
        from reliability.memory import make_policy

        kw = {"gamma_target": self.gamma, "max_iterations": self.max_iter, "n": self.n,
              "kernel": self.kernel, "boundary": self.boundary}
        kw.update(overrides)
        return make_policy(name or self.policy_name, self.matrix, **kw)

    def describe(self) -> dict:
        return {"gamma": self.gamma, "max_iter": self.max_iter, "alpha": self.alpha,
                "counts": self.counts_name or self.counts_file or "study", "sigma_mm": self.sigma,
                "policy": self.policy_name, "n": self.n, "boundary": self.boundary}


def _fmt(x, w=11):
    return f"{x:>{w}.4e}" if isinstance(x, float) and not math.isnan(x) else f"{'nan':>{w}}"


def run(args) -> int:
    import numpy as np

    from reliability import analysis
    from reliability import filter as bf

    sweep_options = [f"--frontier-{k}" for k in ("gammas", "alphas", "boundaries")
                     if getattr(args, f"frontier_{k}", None)]
    if sweep_options and args.frontier is None:
        raise CliError(f"{', '.join(sweep_options)} set the sweep of --frontier, which is not "
                       "given (add --frontier [PREFIX])")
    files = frontier_files(args.frontier) if args.frontier is not None else ()
    st = Settings(args)
    truth = st.matrix
    # A p(z|s) counted on series its model trained on (`in_training_split` > 0 in a `perception
    # export`) is optimistic, as `study --perception matrix` warns of it: said for the filter's
    # (without --truth-counts the perceptions are drawn from it too) and the truth's.
    from perception.selection import CountsTrainingOverlapWarning, training_overlap_note

    note = st.training_overlap_note(drawn=args.truth_counts is None)
    if note:
        warnings.warn(note, CountsTrainingOverlapWarning, stacklevel=2)
    if args.truth_counts is not None:
        from reliability import memory as mem

        try:
            truth = mem.matrix_from_file(args.truth_counts, args.truth_alpha or 0.0, st.n)
        except (OSError, bf.FilterError) as e:
            raise CliError(f"--truth-counts: {e}") from None
        note = training_overlap_note(args.truth_counts, drawn=True)
        if note:
            warnings.warn(f"--truth-counts {note}", CountsTrainingOverlapWarning, stacklevel=2)
    elif args.truth_alpha is not None:
        if st.counts is None:
            raise CliError("--truth-alpha needs counts; the counts file gives only probabilities")
        try:
            truth = bf.matrix_from_counts(st.counts, args.truth_alpha)
        except bf.FilterError as e:
            raise CliError(f"--truth-alpha: {e}") from None
    if args.prune is None:
        args.prune = analysis.default_prune(st.truth_kernel)
    if not (0 <= args.prune < 1):
        raise CliError(f"--prune {args.prune!r} must lie in [0, 1)")
    initial = None
    if args.initial is not None:
        w = np.asarray(args.initial, dtype=float)
        if w.size != 2 * st.n + 1 or not np.isfinite(w).all() or np.any(w < 0) or \
                not w.sum() > 0:
            raise CliError(f"--initial {args.initial}: needs {2 * st.n + 1} finite weights "
                           ">= 0, not all zero")
        w = w / w.max()  # weights near 1e308 summed to inf (and normalised to all zeros)
        initial = w / w.sum()
    for path in (*files, *(partial_frontier_file(f) for f in files[:1])):
        refuse_output_onto_inputs("--frontier", path, [
            ("--counts" if args.counts is not None else "the scenario's memory.counts_file",
             st.counts_file), ("--truth-counts", args.truth_counts),
            ("--scenario", getattr(args, "scenario", None))])
    sweep = _frontier_sweep(args, st) if args.frontier is not None else None  # checked first
    policy = st.policy()
    ceiling = analysis.warn_gamma_ceiling(policy, st.sigma) if st.sigma > 0 else None
    try:
        res = analysis.analyze(policy, truth_matrix=truth, truth_kernel=st.truth_kernel,
                               initial=initial, prune=args.prune)
    except bf.FilterError as e:
        raise CliError(str(e)) from None
    print(f"exact analysis: policy {policy.name}, γ = {st.gamma:.12g}, K = {st.max_iter}, "
          f"α = {st.alpha:g}, counts = {st.counts_file or 'study'}, σ = {st.sigma:g} mm, "
          f"boundary {st.boundary}"
          + (f"; truth: {args.truth_counts} (α {args.truth_alpha or 0:g})"
             if args.truth_counts else
             f"; truth: the counts at α {args.truth_alpha:g}" if args.truth_alpha is not None
             else "")
          + ("" if initial is None else
             "; initial " + " ".join(f"{v:.4g}" for v in initial))
          + f"; prune {args.prune:g}")
    print(f"{'s0':>4} {'P(correct)':>11} {'P(false)':>11} {'P(no stop)':>11} "
          f"{'E[ins|stop]':>11} {'pruned':>11}")
    for r in res["per_status"]:
        print(f"{r['s0']:>4} {_fmt(r['p_correct'])} {_fmt(r['p_false_stop'])} "
              f"{_fmt(r['p_no_stop'])} {r['e_insertions']:>11.4f} {_fmt(r['pruned_mass'])}")
    m = res["mean"]
    print(f"{'mean':>4} {_fmt(m['p_correct'])} {_fmt(m['p_false_stop'])} {_fmt(m['p_no_stop'])} "
          f"{m['e_insertions']:>11.4f} {_fmt(m['pruned_mass'])}")
    out = {"per_status": res["per_status"], "mean": m, "settings": st.describe(),
           "nodes": res["nodes"]}
    if args.truth_counts is not None:
        out["settings"]["truth_counts"] = str(args.truth_counts)
    # what weights the mean row and what the enumeration dropped below (both change figures)
    out["settings"]["initial"] = "uniform" if initial is None else [float(v) for v in initial]
    out["settings"]["prune"] = float(args.prune)
    if ceiling is not None:  # γ that repeated perceptions of M with u = 0 settle at (σ > 0)
        out["gamma_ceiling"] = ceiling
    if args.truth_counts is not None or args.truth_alpha is not None:
        # the perceptions the analysis draws are not the filter's own p(z|s)
        out["settings"]["truth_alpha"] = float(args.truth_alpha or 0.0)
    if args.frontier is not None:
        out["frontier"] = _frontier(args, st, truth, initial, *sweep)
    if args.json:
        emit_json(out)
    return 0


def frontier_files(prefix) -> tuple:
    """(PREFIX.csv, PREFIX.png) of `--frontier PREFIX`, a dot in PREFIX kept (`pre.v2` ->
    `pre.v2.csv`; a PREFIX given as one of the two files names both), each refused as
    `out_file_type` refuses an output (a folder, a path under a file, unwritable) before the
    sweep rather than after it."""
    import argparse
    from pathlib import Path

    from twin.cli_common import out_file_type

    given, prefix = prefix, Path(prefix)
    if prefix.suffix in (".csv", ".png"):
        prefix = prefix.with_suffix("")
    paths = tuple(prefix.with_name(prefix.name + ext) for ext in (".csv", ".png"))
    # (and the sweep's PREFIX.partial.csv, 8 bytes longer: a name that fits only the CSV
    # failed after the whole sweep)
    for path in (*paths, partial_frontier_file(paths[0])):
        try:
            out_file_type(str(path))
        except argparse.ArgumentTypeError as e:
            raise CliError(f"--frontier {given}: {e}") from None
    return paths


def _frontier_sweep(args, st):
    """(γ values, α values) of the --frontier sweep, checked before any analysis runs."""
    from reliability import analysis

    if st.counts is None:
        raise CliError("--frontier needs counts (α sweeps smooth them); the file gives only "
                       "probabilities")
    gammas = tuple(args.frontier_gammas or analysis.DEFAULT_GAMMAS)
    alphas = tuple(args.frontier_alphas or analysis.DEFAULT_ALPHAS)
    for g in gammas:
        if not (0 < g < 1):
            raise CliError(f"--frontier-gammas: γ = {g!r} must lie in (0, 1)")
    for a in alphas:
        if not (math.isfinite(a) and a >= 0):
            raise CliError(f"--frontier-alphas: α = {a!r} must be >= 0")
    return gammas, alphas


def _frontier(args, st, truth, initial, gammas, alphas) -> dict:
    """The γ × α sweep against the same truth (--truth-counts / --truth-alpha), initial
    distribution and pruning as the table above it."""
    from reliability import analysis
    from reliability import filter as bf
    from twin.cli_common import interrupts_held

    boundaries = tuple(args.frontier_boundaries or (st.boundary,))
    policies = ("with_memory", "bayes_stop", "without_memory")
    kernel = None
    if st.sigma > 0:
        kernel = {b: bf.transition_kernel(st.n, st.width_mm, st.sigma, st.edges_mm,
                                          clip=b == "clip") for b in boundaries}
    csv_path, png_path = frontier_files(args.frontier)
    kept, bars = {}, []  # kept["rows"]: the points finished so far (analysis.frontier's list)

    def bar(it):
        bars.append(progress(it, total=len(it), desc="frontier", quiet=args.quiet))
        return bars[-1]

    try:
        rows = analysis.frontier(
            st.counts, gammas=gammas, alphas=alphas, max_iterations=st.max_iter,
            policies=policies, n=st.n, kernel=kernel, truth_kernel=st.truth_kernel,
            boundary=boundaries, progress=bar, truth_matrix=truth, initial=initial,
            prune=args.prune, on_row=lambda done: kept.update(rows=done))
    except KeyboardInterrupt:  # (SIGTERM too: Terminated) what had finished is kept
        for b in bars:
            b.close()
        _keep_partial_frontier(list(kept.get("rows", ())), analysis.frontier_jobs(
            gammas, alphas, policies, boundaries), csv_path, png_path)
        raise
    # The pair whole or as it was: each file in one piece (an interrupt or a full disk once
    # left a cut table), the figure on disk before the table replaces the old one
    # (`_write_frontier`), and both with interrupts held (a Ctrl-C between the two left the new
    # table beside the old figure); the figure takes about a second.
    with interrupts_held():
        _write_frontier(rows, csv_path, png_path, args, st)
    print(f"frontier: {len(rows)} points -> {csv_path}, {png_path}")
    for r in rows:
        print(f"  {r['policy']:<14} {r['boundary']:<4} α={r['alpha']:<4g} γ={r['gamma']:<12.10g} "
              f"P(false)={r['p_false_stop']:.3e} P(no stop)={r['p_no_stop']:.3e} "
              f"E[ins, all]={r['e_insertions_all']:.4f}")
    return {"csv": str(csv_path), "png": str(png_path), "rows": rows}


def partial_frontier_file(csv_path):
    """PREFIX.partial.csv beside PREFIX.csv: the points an interrupted sweep had finished."""
    from pathlib import Path

    csv_path = Path(csv_path)
    return csv_path.with_name(csv_path.name[:-len(".csv")] + ".partial.csv")


def _keep_partial_frontier(rows, jobs, csv_path, png_path) -> None:
    """An interrupted sweep (Ctrl-C, SIGTERM): the `rows` it had finished (the first of
    `jobs`, in order) written to PREFIX.partial.csv, in one piece with interrupts held, and
    stderr says how many of the sweep's points they are and which are missing. PREFIX.csv and
    PREFIX.png are a whole sweep's: left as they were (no figure is drawn from a part)."""
    import sys

    from reliability import analysis
    from twin.cli_common import interrupts_held

    if not rows:
        print(f"ffc-twin reliability analyze: the frontier sweep was interrupted before its "
              f"first of {len(jobs)} points finished: nothing written ({csv_path} and "
              f"{png_path} left as they were)", file=sys.stderr, flush=True)
        return
    partial = partial_frontier_file(csv_path)
    try:
        with interrupts_held():
            analysis.write_frontier_csv(rows, partial)
    except OSError as e:
        print(f"ffc-twin reliability analyze: the frontier sweep was interrupted after "
              f"{len(rows)} of {len(jobs)} points, which could not be written to {partial} "
              f"({e.strerror or e})", file=sys.stderr, flush=True)
        return
    missing = {}  # (policy, boundary, α) -> the γ not computed, in order
    for name, b, alpha, gamma in jobs[len(rows):]:
        missing.setdefault((name, b, alpha), []).append(gamma)
    left = "; ".join(
        f"{name} α={alpha:g}" if name == "without_memory" else  # (no γ: one point per α)
        f"{name} {b} α={alpha:g} γ={', '.join(f'{g:.10g}' for g in gammas)}"
        for (name, b, alpha), gammas in missing.items())
    print(f"ffc-twin reliability analyze: the frontier sweep was interrupted: {len(rows)} of "
          f"{len(jobs)} points finished, written to {partial} (a partial sweep: no figure; "
          f"{csv_path} and {png_path} left as they were); not computed: {left}",
          file=sys.stderr, flush=True)


def _write_frontier(rows, csv_path, png_path, args, st):
    """PREFIX.csv and PREFIX.png, both new or both as they were: the figure is drawn into its
    temporary file and flushed to disk first, then the table replaces the old one, then the
    figure does (a figure that did not fit on the disk once left the new table beside the old
    figure). Left behind only by a rename that fails after the table's (as good as never)."""
    import os
    import stat

    import matplotlib

    from reliability import analysis
    from twin.cli_common import atomic_output

    # The table's truth: --truth-counts, the counts at --truth-alpha, else the filter's own
    # p(z|s) at its α (as the table; the frontier's α then sweeps only the filter).
    truth_name = (f"truth {args.truth_counts}" if args.truth_counts is not None
                  else f"truth α = {args.truth_alpha:g}" if args.truth_alpha is not None
                  else f"truth = the counts at α = {st.alpha:g}")
    # (a file object has no extension to tell matplotlib the format: PNG, whatever the rc)
    with atomic_output(png_path, "wb") as f, matplotlib.rc_context({"savefig.format": "png"}):
        analysis.plot_frontier(rows, f, title=(
            f"Algorithm 1, exact (K = {st.max_iter}, {truth_name})"))
        # On disk before the table is replaced: a full disk found by this flush (or fsync)
        # leaves both files as they were (atomic_output removes the figure's temporary).
        f.flush()
        if stat.S_ISREG(os.fstat(f.fileno()).st_mode):  # (not a FIFO, /dev/stdout)
            os.fsync(f.fileno())
        analysis.write_frontier_csv(rows, csv_path)
    # an earlier interrupted sweep's part, superseded by this whole one
    partial_frontier_file(csv_path).unlink(missing_ok=True)

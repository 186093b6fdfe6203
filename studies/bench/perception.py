"""Perception benchmark: TCN inference latency (batch 1) and throughput (batch 1024), one thread by default.

Throughput is timed on a ready (1024, T, 3) float32 array and on a list of raw longer series
(the input check, the cut to T and the stacking included). Batch 1 is also timed with a recording
session named (`predict(..., sessions=...)`, as live strokes with perception.session and the
bank tier call it) when the model has session maps. Each figure is the best of 5 rounds, the
median round printed beside it.

`python -m studies.bench.perception [--model DIR] [--repeats N] [--json]` or
`ffc-twin bench perception -- [--model DIR] ...`. Prints figures; asserts nothing (timings are
machine-dependent). Uses the shipped default model unless --model is given; with no trained
model available it measures a freshly initialised TCN of the default configuration (same cost).
An ensemble model is timed as shipped (all members, one stacked pass).
"""

import time

from studies.bench import bench_parser, run_as_script
from twin.cli_common import positive_int, seed_type, thread_count


def _parser(prog=None):
    p = bench_parser("perception", prog, description=__doc__.splitlines()[0])
    p.add_argument("--model", metavar="DIR", default=None,
                   help="model folder (default: the shipped perception/default_model)")
    p.add_argument("--threads", type=thread_count, default=1,
                   help="torch threads, 1..256 (default 1)")
    p.add_argument("--repeats", type=positive_int, default=2000,
                   help=f"batch-1 calls timed per figure, as {ROUNDS} rounds of N // {ROUNDS} "
                   f"calls (N rounded down to a multiple of {ROUNDS}, at least {ROUNDS}; the "
                   "best and the median round's mean are reported; the full-sequence net's "
                   "figure times N // 4, at least one call a round)")
    p.add_argument("--batches", type=positive_int, default=20,
                   help=f"batch-1024 calls timed per figure, in {ROUNDS} rounds as --repeats "
                   "(the full-sequence net's: N // 2, at least one a round)")
    p.add_argument("--seed", type=seed_type, default=0,
                   help="seed of the random input series timed (and of the untrained TCN's "
                   "weights when no model is shipped; default 0)")
    return p


ROUNDS = 5


def _calls_per_round(calls: int, rounds: int = ROUNDS) -> int:
    return max(1, calls // rounds)


def _time_calls(fn, calls: int, rounds: int = ROUNDS):
    """(best, median) mean seconds per call over `rounds` rounds of `_calls_per_round(calls)`
    calls: the best is the least disturbed by other load, the median shows the spread."""
    import statistics

    per_round = _calls_per_round(calls, rounds)
    means = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(per_round):
            fn()
        means.append((time.perf_counter() - t0) / per_round)
    return min(means), statistics.median(means)


def _mapped_session(clf) -> str:
    """A recording session the model maps to its own labels (the first by name; "" if it has no
    session maps): the anchor session is read unmapped, so naming it would time nothing more."""
    names = set()
    for t in clf.transitions:
        if t is not None:
            names.update(t["transitions"])
    return clf.check_session(min(names)) if names else ""


def _rounds(calls: int) -> str:
    k = _calls_per_round(calls)
    return f"best of {ROUNDS} rounds of {k} call{'s' if k != 1 else ''}"


def main(argv=None, prog=None) -> dict:
    args = _parser(prog).parse_args(argv)
    from perception.cmd_common import torch_threads

    with torch_threads(args.threads):  # (the caller's count back after it)
        return _measure(args)


def _measure(args) -> dict:
    import numpy as np
    import torch

    from perception.model import Classifier, ModelError, load_model
    from perception.tcn import Tcn, TcnConfig, count_parameters

    try:
        clf = load_model(args.model)
        source = str(clf.model_dir)
    except ModelError as e:
        if args.model:
            raise
        print(f"no trained model ({e}); timing an untrained default TCN")
        torch.manual_seed(args.seed)
        clf = Classifier(Tcn(TcnConfig()))
        source = "untrained TcnConfig()"
    cfg = clf.config
    rng = np.random.default_rng(np.random.SeedSequence(args.seed))
    one = (rng.normal(0, 50, size=(1, cfg.length, 3))).astype(np.float32)
    big = (rng.normal(0, 50, size=(1024, cfg.length, 3))).astype(np.float32)
    # As a caller holds recordings: a list of raw (L, 3) float64 series longer than T (the
    # published median is 68), which `prepare` checks, cuts and stacks.
    raw = list(rng.normal(0, 50, size=(1024, cfg.length + 4, 3)))
    for _ in range(50):
        clf.predict(one)
    clf.predict(big)
    lat, lat_med = _time_calls(lambda: clf.predict(one), args.repeats)
    # As live strokes with perception.session and the bank tier call it: each member's
    # probabilities through that session's label map too.
    session = _mapped_session(clf)
    lat_ses = lat_ses_med = None
    if session:
        for _ in range(50):
            clf.predict(one, sessions=[session])
        lat_ses, lat_ses_med = _time_calls(lambda: clf.predict(one, sessions=[session]),
                                           args.repeats)
    thr, thr_med = _time_calls(lambda: clf.predict(big), args.batches)
    thr_raw, thr_raw_med = _time_calls(lambda: clf.predict(raw), args.batches)
    # Same figure through the plain full-sequence network(s), for reference.
    x1 = torch.from_numpy(one)

    def full(x):
        return [m(x) for m in clf.models]

    with torch.no_grad():
        full_repeats, full_batches = max(1, args.repeats // 4), max(1, args.batches // 2)
        lat_full, lat_full_med = _time_calls(lambda: full(x1), full_repeats)
        xb = torch.from_numpy(big)
        thr_full, thr_full_med = _time_calls(lambda: full(xb), full_batches)
    figures = {
        "model": source,
        "threads": torch.get_num_threads(),
        "members": clf.members,
        # As the model card counts them (weight norm's g and v apart); the inference copies
        # fold g into the weights, one number per output channel fewer.
        "parameters": clf.members * count_parameters(Tcn(cfg)),
        "inference_weights": sum(count_parameters(m) for m in clf.models),
        "length": cfg.length,
        "batch1_latency_ms": lat * 1e3,
        "batch1024_series_per_s": 1024 / thr,
        "batch1024_raw_list_series_per_s": 1024 / thr_raw,
        "full_net_batch1_latency_ms": lat_full * 1e3,
        "full_net_batch1024_series_per_s": 1024 / thr_full,
        "rounds": ROUNDS,
        "batch1_calls_per_round": _calls_per_round(args.repeats),
        "batch1024_calls_per_round": _calls_per_round(args.batches),
        "batch1_latency_median_ms": lat_med * 1e3,
        "batch1024_median_series_per_s": 1024 / thr_med,
        "batch1024_raw_list_median_series_per_s": 1024 / thr_raw_med,
        "full_net_batch1_latency_median_ms": lat_full_med * 1e3,
        "full_net_batch1024_median_series_per_s": 1024 / thr_full_med,
        # None: the model has no session maps (then a named session reads unmapped).
        "session": session or None,
        "batch1_session_latency_ms": None if lat_ses is None else lat_ses * 1e3,
        "batch1_session_latency_median_ms": None if lat_ses is None else lat_ses_med * 1e3,
    }
    print(f"perception bench ({source}, {figures['threads']} thread(s), "
          f"{figures['members']} TCN(s), {figures['parameters']:,} parameters "
          f"({figures['inference_weights']:,} weights with the weight norm folded), "
          f"T={cfg.length})")
    print(f"  predict, batch 1:     {figures['batch1_latency_ms']:.3f} ms per call "
          f"(target <= 1 ms; {_rounds(args.repeats)}, median "
          f"{figures['batch1_latency_median_ms']:.3f} ms)")
    if session:
        print(f"  predict, batch 1, session {session}: "
              f"{figures['batch1_session_latency_ms']:.3f} ms per call ({_rounds(args.repeats)}"
              f", median {figures['batch1_session_latency_median_ms']:.3f} ms)")
    else:
        print("  predict, batch 1, with a session: not timed (the model has no session maps)")
    print(f"  predict, batch 1024:  {figures['batch1024_series_per_s']:,.0f} series/s "
          f"(target >= 20,000; {_rounds(args.batches)}, median "
          f"{figures['batch1024_median_series_per_s']:,.0f})")
    print(f"  the same from a list of raw {cfg.length + 4}-sample series: "
          f"{figures['batch1024_raw_list_series_per_s']:,.0f} series/s ({_rounds(args.batches)}"
          f", median {figures['batch1024_raw_list_median_series_per_s']:,.0f})")
    print(f"  full-sequence net:    {figures['full_net_batch1_latency_ms']:.3f} ms batch 1 "
          f"({_rounds(full_repeats)}, median {figures['full_net_batch1_latency_median_ms']:.3f}"
          f" ms), {figures['full_net_batch1024_series_per_s']:,.0f} series/s batch 1024 "
          f"({_rounds(full_batches)}, median "
          f"{figures['full_net_batch1024_median_series_per_s']:,.0f})")
    return figures


if __name__ == "__main__":
    run_as_script("perception", main)

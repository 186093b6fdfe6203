"""Perception benchmark: TCN inference latency (batch 1) and throughput (batch 1024), one thread.

Throughput is timed on a ready (1024, T, 3) float32 array and on a list of raw longer series
(the input check, the cut to T and the stacking included).

`python -m studies.bench.perception [--model DIR] [--repeats N] [--json]` or
`ffc-twin bench perception -- [--model DIR] ...`. Prints figures; asserts nothing (timings are
machine-dependent). Uses the shipped default model unless --model is given; with no trained
model available it measures a freshly initialised TCN of the default configuration (same cost).
An ensemble model is timed as shipped (all members, one stacked pass).
"""

import argparse
import sys
import time

from twin.cli_common import positive_int, seed_type


def _parser():
    p = argparse.ArgumentParser(prog="bench perception", description=__doc__.splitlines()[0])
    p.add_argument("--model", metavar="DIR", default=None, help="model folder (default: shipped)")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1)")
    p.add_argument("--repeats", type=positive_int, default=2000, help="batch-1 calls timed")
    p.add_argument("--batches", type=positive_int, default=20, help="batch-1024 calls timed")
    p.add_argument("--seed", type=seed_type, default=0)
    p.add_argument("--json", action="store_true", help="figures as JSON on the last line")
    return p


def _time_calls(fn, calls: int, rounds: int = 5):
    """Best mean seconds per call over `rounds` rounds (the least disturbed by other load)."""
    best = float("inf")
    per_round = max(1, calls // rounds)
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(per_round):
            fn()
        best = min(best, (time.perf_counter() - t0) / per_round)
    return best


def main(argv=None) -> dict:
    args = _parser().parse_args(argv)
    import numpy as np
    import torch

    from perception.model import Classifier, ModelError, load_model
    from perception.tcn import Tcn, TcnConfig, count_parameters

    torch.set_num_threads(args.threads)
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
    lat = _time_calls(lambda: clf.predict(one), args.repeats)
    thr = _time_calls(lambda: clf.predict(big), args.batches)
    thr_raw = _time_calls(lambda: clf.predict(raw), args.batches)
    # Same figure through the plain full-sequence network(s), for reference.
    x1 = torch.from_numpy(one)

    def full(x):
        return [m(x) for m in clf.models]

    with torch.no_grad():
        lat_full = _time_calls(lambda: full(x1), max(1, args.repeats // 4))
        xb = torch.from_numpy(big)
        thr_full = _time_calls(lambda: full(xb), max(1, args.batches // 2))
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
    }
    print(f"perception bench ({source}, {figures['threads']} thread(s), "
          f"{figures['members']} TCN(s), {figures['parameters']:,} parameters "
          f"({figures['inference_weights']:,} weights with the weight norm folded), "
          f"T={cfg.length})")
    print(f"  predict, batch 1:     {figures['batch1_latency_ms']:.3f} ms per call "
          "(target <= 1 ms)")
    print(f"  predict, batch 1024:  {figures['batch1024_series_per_s']:,.0f} series/s "
          "(target >= 20,000)")
    print(f"  the same from a list of raw {cfg.length + 4}-sample series: "
          f"{figures['batch1024_raw_list_series_per_s']:,.0f} series/s")
    print(f"  full-sequence net:    {figures['full_net_batch1_latency_ms']:.3f} ms batch 1, "
          f"{figures['full_net_batch1024_series_per_s']:,.0f} series/s batch 1024")
    return figures


if __name__ == "__main__":
    from twin.cli_common import emit_json

    result = main(sys.argv[1:])
    if "--json" in sys.argv[1:]:
        emit_json(result)

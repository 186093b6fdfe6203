"""`ffc-twin bench reliability`: timings of the memory module (prints figures, asserts nothing).

Figures (one process; numpy's element-wise kernels use one core; each printed line says
how many runs it is the best of):
- the batched filter on --beliefs beliefs (default 10^6): shift (Eq. 1), update (Eq. 2),
  estimate, and the whole step, best of --repeats runs;
- the exact analysis at γ = 0.999, K = 8 (study counts) for with_memory and bayes_stop, and
- the matrix tier: episodes per second of `run_matrix_episodes` (with_memory, K = 10), each
  best of max(1, --repeats // 2) runs;
- the MemorySystem LeafSystem: seconds per processed stroke and per idle periodic check, best
  of --repeats runs after one warm-up run.
"""

import os
import time

from studies.bench import bench_parser, run_as_script
from twin.cli_common import positive_int, seed_type

_CPU = {}


def _best(fn, repeats, label=None):
    """Best wall time of `repeats` runs; the CPU time of that run goes to _CPU[label] (on a
    shared, oversubscribed machine the CPU time is the steadier figure)."""
    times, cpus = [], []
    out = None
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        times.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    if label is not None:
        _CPU[label] = cpus[times.index(min(times))]  # (not min(cpus): another run's)
    return min(times), out


def main(argv=None, prog=None) -> dict:
    parser = bench_parser("reliability", prog,
                          description="timings of the memory module (prints figures, asserts "
                                      "nothing)")
    parser.add_argument("--beliefs", type=positive_int, default=1_000_000,
                        help="beliefs in the batched-filter timings (default 1,000,000)")
    parser.add_argument("--episodes", type=positive_int, default=200_000,
                        help="matrix-tier episodes (with_memory, K = 10) per timing of "
                             "run_matrix_episodes (default 200,000)")
    parser.add_argument("--repeats", type=positive_int, default=5,
                        help="runs per filter and MemorySystem figure, the best kept; the "
                             "exact analysis and matrix tier take max(1, N // 2) (default 5)")
    parser.add_argument("--seed", type=seed_type, default=0,
                        help="seed of the random beliefs, actions, perceptions and episodes "
                             "(default 0)")
    args = parser.parse_args(argv)

    import numpy as np

    from reliability import filter as bf
    from reliability.algorithm1 import run_matrix_episodes
    from reliability.analysis import analyze
    from reliability.memory import _SHARED_MEMOS, make_policy

    rng = np.random.default_rng(np.random.SeedSequence(args.seed))
    M = bf.matrix_from_counts(bf.STUDY_COUNTS)
    B = args.beliefs
    P = rng.dirichlet(np.ones(7), size=B)
    u = rng.integers(-3, 4, size=B)
    z = rng.integers(-3, 4, size=B)
    fig = {"beliefs": B, "load_average_1min": os.getloadavg()[0]}
    t_shift, Pt = _best(lambda: bf.shift(P, u), args.repeats, "shift")
    t_update, (Pn, _) = _best(lambda: bf.update(Pt, z, M), args.repeats, "update")
    t_est, _ = _best(lambda: bf.estimate(Pn), args.repeats, "estimate")
    t_step, _ = _best(lambda: bf.estimate(bf.update(bf.shift(P, u), z, M)[0]), args.repeats,
                      "step")
    fig.update(shift_s=t_shift, update_s=t_update, estimate_s=t_est, step_s=t_step)
    fig.update({f"{k}_cpu_s": v for k, v in _CPU.items()})
    print(f"filter on {B} beliefs: shift {t_shift:.3f} s, update {t_update:.3f} s, "
          f"estimate {t_est:.3f} s, step {t_step:.3f} s wall (best of {args.repeats}; "
          f"load average {fig['load_average_1min']:.2f})")
    print(f"  CPU time: shift {_CPU['shift']:.3f} s, update {_CPU['update']:.3f} s, "
          f"estimate {_CPU['estimate']:.3f} s, step {_CPU['step']:.3f} s")

    half = max(1, args.repeats // 2)
    for name in ("with_memory", "bayes_stop"):
        def exact(name=name):
            _SHARED_MEMOS.clear()  # cold: bayes_stop's DP values are not reused across runs
            return analyze(make_policy(name, M, gamma_target=0.999, max_iterations=8))

        t, res = _best(exact, half)
        fig[f"exact_{name}_s"] = t
        fig[f"exact_{name}_p_false_stop"] = res["mean"]["p_false_stop"]
        fig[f"exact_{name}_e_insertions"] = res["mean"]["e_insertions"]
        print(f"exact analysis {name} (γ = 0.999, K = 8, the study's Table 2 p(z|s)): "
              f"{t:.4f} s, P(false stop) "
              f"{res['mean']['p_false_stop']:.4e}, E[ins|stop] {res['mean']['e_insertions']:.4f} "
              f"(best of {half})")

    policy = make_policy("with_memory", M, gamma_target=0.999, max_iterations=10)
    s0 = rng.integers(-3, 4, size=args.episodes)
    t, _ = _best(lambda: run_matrix_episodes(policy, s0, np.random.default_rng(args.seed)),
                 half)
    fig["matrix_episodes_per_s"] = args.episodes / t
    print(f"matrix tier: {args.episodes} episodes in {t:.3f} s = "
          f"{args.episodes / t:,.0f} episodes/s (best of {half})")

    fig.update(_bench_system(M, args.repeats))
    print(f"MemorySystem: {fig['system_stroke_s'] * 1e6:.1f} µs per stroke, "
          f"{fig['system_idle_check_s'] * 1e6:.1f} µs per idle check (best of {args.repeats}, "
          "after a warm-up run)")
    return fig


def _bench_system(M, repeats):
    """Best (seconds per stroke, seconds per idle check) of `repeats` runs, each on a fresh
    MemorySystem (a run's strokes change the memory the next run would start from), after one
    untimed warm-up run (the first pays Drake's and numpy's first-call costs)."""
    from pydrake.systems.analysis import Simulator

    from reliability.memory import MemoryModule
    from reliability.system import MemorySystem

    period = 0.001
    idle_steps, strokes = 2000, 200

    def run():
        system = MemorySystem(MemoryModule(M), period_s=period)
        sim = Simulator(system)
        ctx = sim.get_mutable_context()
        system.perception_port.FixValue(ctx, [0.0, 0.0])
        system.action_port.FixValue(ctx, [0.0])
        sim.Initialize()
        t0 = time.perf_counter()
        sim.AdvanceTo(idle_steps * period)
        idle = (time.perf_counter() - t0) / idle_steps
        t0 = time.perf_counter()
        for k in range(1, strokes + 1):
            system.perception_port.FixValue(ctx, [float(k), 0.0])
            sim.AdvanceTo(ctx.get_time() + period)
        return (time.perf_counter() - t0) / strokes, idle

    run()
    runs = [run() for _ in range(repeats)]
    return {"system_stroke_s": min(r[0] for r in runs),
            "system_idle_check_s": min(r[1] for r in runs)}


if __name__ == "__main__":
    run_as_script("reliability", main)

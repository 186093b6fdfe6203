"""The three tiers of a study, each turning one unit of trials into `Columns` for one variant.

- `physics`: `twin.episode.run_episode(scenario, offset_mm, seed, variant)` per trial (the full
  Drake closed loop; unit size 1).
- `matrix`: perceptions drawn from p(z|s) directly (`reliability.algorithm1`), no sensor, no TCN.
- `bank`: series drawn from a bank folder and perceived by the TCN (`studies.bank`).

A tier is built inside each worker from a picklable `spec` dict (scenario YAML text, options):
diagrams, models and policies are never pickled. `make_tier(spec)` is the only entry point.
"""

import time
from pathlib import Path

import numpy as np

from studies.batched import Columns, columns_from_episodes, run_batched

VARIANTS = ("with_memory", "without_memory")
TIERS = ("physics", "matrix", "bank")


class TierError(ValueError):
    """A tier that cannot run here (missing module, model or bank); says what to do."""


def actuation_truth_kernel(scenario):
    """How the matrix tier's true status moves under an action: with actuation noise
    (`memory.actuation_sigma_mm` > 0) by the clipped kernel, None without (Eq. 1, the plain
    shift clip(s + u)). The TCN tiers' world is another at σ = 0: `analysis_truth_kernel`."""
    s = scenario
    if s.memory.actuation_sigma_mm <= 0:
        return None
    return real_widths_kernel(scenario)


def real_widths_kernel(scenario):
    """T[u + 2n, s, s'] of a continuous offset uniform within each region (its real width: M
    = [P_L, P_R], the others δ) moved by u·δ + ε, ε ~ N(0, σ²) (σ = memory.actuation_sigma_mm,
    0 included), the landing labelled clipped to ±n (`reliability.filter.transition_kernel`,
    clip=True)."""
    from reliability.filter import transition_kernel

    s = scenario
    return transition_kernel(s.regions.n, s.regions.width_mm, s.memory.actuation_sigma_mm,
                             s.regions.edges_mm, clip=True)


def analysis_truth_kernel(scenario, tier: str):
    """How the true status moves in `tier`'s world, as the study's exact analysis models it
    (`studies.report.analyses`; None: Eq. 1's shift).

    The matrix tier moves statuses: its own world, `actuation_truth_kernel`. The TCN tiers
    (bank, physics) move a continuous offset by u·δ (+ ε) and label where it lands; M is wider
    than δ (0.838 mm against 0.5 mm by default), so from M a wrong ŝ = ±1 often leaves the FFC
    in M, which Eq. 1 (s + u = ±1) does not. Their analysis takes the real-widths kernel at the
    scenario's σ, σ = 0 included (with Eq. 1 at σ = 0 the analysis of a bank drawn per region,
    independent strokes, lay a quarter to a third above the false-stop rates the study
    measured, a gap the report put down to a correlation there was none of). What it still
    leaves out (the offset not uniform within a region after moves, offsets past ±n) the
    report lists (`studies.report.outside_ci_text`)."""
    if tier == "matrix":
        return actuation_truth_kernel(scenario)
    return real_widths_kernel(scenario)


def analysis_world(scenario, tier: str) -> dict:
    """`analysis_truth_kernel`'s model in words, for summary.json (`analysis_world`) and the
    report: `status_moves` "shift" (Eq. 1: s <- clip(s + u, -n, n)) or "real_widths_kernel"
    (`real_widths_kernel`), at `actuation_sigma_mm`."""
    shift = tier == "matrix" and scenario.memory.actuation_sigma_mm <= 0
    return {"status_moves": "shift" if shift else "real_widths_kernel",
            "actuation_sigma_mm": float(scenario.memory.actuation_sigma_mm)}


def make_policy(scenario, variant: str):
    """The reliability Policy for a variant name (`reliability.memory.POLICIES`)."""
    from reliability import memory

    if variant not in memory.POLICIES:
        raise TierError(f"unknown variant {variant!r} (known: {', '.join(memory.POLICIES)})")
    return memory.policy_from_scenario(variant, scenario)


def _scenario(spec):
    from twin.scenario import LoadScenario

    return LoadScenario(data=spec["scenario_yaml"], scenario_name=spec["scenario_name"])


class PhysicsTier:
    """`twin.episode.run_episode` per trial; the TCN is loaded once per worker and passed in
    (where run_episode takes `classifier=`), the diagram is rebuilt per episode by run_episode."""

    name = "physics"

    def __init__(self, spec):
        import inspect

        import torch

        from twin.episode import run_episode

        torch.set_num_threads(int(spec.get("torch_threads", 1)))
        self.scenario = _scenario(spec)
        self._run = run_episode
        self._kwargs = {}
        if "classifier" in inspect.signature(run_episode).parameters:
            from perception.selection import scenario_classifier

            # The physics station's strokes: the twin-domain model unless model_dir is set.
            self._kwargs["classifier"] = scenario_classifier(self.scenario, "twin")

    def run_unit(self, unit, variant) -> Columns:
        episodes = []
        for off, seed in zip(unit.offsets_mm.tolist(), unit.seeds.tolist(), strict=True):
            ep = self._run(self.scenario, float(off), int(seed), variant, **self._kwargs)
            if ep.variant != variant:
                raise TierError(f"run_episode returned variant {ep.variant!r} for {variant!r}")
            episodes.append(ep)
        return columns_from_episodes(variant, unit.trials, episodes)


class _BatchedTier:
    def __init__(self, spec):
        self.scenario = _scenario(spec)
        self.policies = {}

    def policy(self, variant):
        if variant not in self.policies:
            self.policies[variant] = make_policy(self.scenario, variant)
        return self.policies[variant]

    def _geometry(self):
        s = self.scenario
        return dict(edges_mm=list(s.regions.edges_mm), width_mm=s.regions.width_mm,
                    n=s.regions.n, max_iterations=s.memory.max_iterations,
                    actuation_sigma_mm=s.memory.actuation_sigma_mm)

    def run_unit(self, unit, variant) -> Columns:
        rng = unit.episode_rng()
        return run_batched(self.policy(variant), variant, unit.trials, unit.offsets_mm,
                           unit.seeds, self.perceive, rng, **self._geometry())


class MatrixTier(_BatchedTier):
    """Perceptions from the memory module's own p(z|s): `reliability.algorithm1`.

    The model's world: the true status follows the actions, s <- clip(s + u, -n, n) (or the
    clipped actuation kernel when `memory.actuation_sigma_mm` > 0), s0 = the status of the
    continuous initial offset. Exactly the model of `reliability.analysis`, so a large matrix
    study must agree with the exact analysis (a test). `true_offset_mm` is recorded only at
    iteration 0 (the world has statuses, not offsets, after that), and not even there with
    actuation noise (the first stroke lands off the initial offset).
    """

    name = "matrix"

    def __init__(self, spec):
        super().__init__(spec)
        self.truth_kernel = actuation_truth_kernel(self.scenario)

    def run_unit(self, unit, variant) -> Columns:
        from reliability.algorithm1 import run_matrix_episodes
        from twin.regions import status_of_offset

        s = self.scenario
        rng = unit.episode_rng()
        policy = self.policy(variant)
        s0 = np.atleast_1d(status_of_offset(unit.offsets_mm, s.regions.edges_mm,
                                            s.regions.width_mm, s.regions.n, clip=True))
        res = run_matrix_episodes(policy, s0.astype(np.int64), rng,
                                  truth_matrix=self.policy("with_memory").matrix,
                                  truth_kernel=self.truth_kernel, record_iterations=True)
        return columns_from_matrix(variant, unit, res,
                                   first_offset_known=self.truth_kernel is None)


def columns_from_matrix(variant, unit, res, first_offset_known: bool = True) -> Columns:
    """Columns of a `run_matrix_episodes(..., record_iterations=True)` result.
    `first_offset_known` False (actuation noise: the first stroke, a zero move, lands off the
    initial offset through the kernel): `true_offset_mm` NaN at iteration 0 as well; the
    initial offset there once contradicted the row's own `true_status` (12 % of the rows at
    σ = 0.1 mm)."""
    from reliability.algorithm1 import OUTCOME_CODES

    B, K = res["action"].shape
    ins = res["insertions"]
    done = np.arange(K)[None, :] < ins[:, None]  # (B, K) strokes made
    b_idx, k_idx = np.nonzero(done)
    stop_it = res["stop_iteration"]
    trials = unit.trials
    true_status = res["true_status"][b_idx, k_idx]
    iterations = {
        "trial": trials[b_idx], "iteration": k_idx.astype(np.int64),
        "action": res["action"][b_idx, k_idx], "true_status": true_status,
        "true_offset_mm": np.where((k_idx == 0) & first_offset_known,
                                   unit.offsets_mm[b_idx], np.nan),
        "perception": res["perception"][b_idx, k_idx],
        "estimate": res["estimate"][b_idx, k_idx],
        "reliability": res["reliability"][b_idx, k_idx],
        "inserted": (true_status == 0).astype(np.int64),
        "zero_mass": np.asarray(res["zero_mass"])[b_idx, k_idx].astype(bool),
        "stop": (stop_it[b_idx] == k_idx),
    }
    names = np.array([OUTCOME_CODES[c] for c in sorted(OUTCOME_CODES)], dtype=object)
    outcome = names[np.asarray(res["outcome"], dtype=np.int64)]
    trial_cols = {"trial": trials, "initial_offset_mm": unit.offsets_mm.astype(float),
                  "seed": unit.seeds.astype(np.int64), "outcome": outcome,
                  "insertions": ins.astype(np.int64), "fault": np.full(B, "", dtype=object)}
    return Columns(variant=variant, trials=trial_cols, iterations=iterations)


class BankTier(_BatchedTier):
    name = "bank"

    def __init__(self, spec):
        import torch

        from perception.model import load_model
        from studies.bank import Bank, BankPerceiver

        super().__init__(spec)
        torch.set_num_threads(int(spec.get("torch_threads", 1)))
        s = self.scenario
        self.classifier = load_model(spec["model_dir"] or None)
        # At the model's own length (as the study command checked the bank), not
        # perception.length, the training setting.
        self.bank = Bank(spec["bank_dir"], length=self.classifier.config.length, n=s.regions.n,
                         neighbors=int(spec["bank_neighbors"]), edges_mm=s.regions.edges_mm,
                         width_mm=s.regions.width_mm,
                         min_peak_counts=s.hardware.min_stroke_peak_counts)
        self.perceive = BankPerceiver(self.bank, self.classifier,
                                      cache=bool(spec.get("bank_cache", True)))


def make_tier(spec):
    tier = spec["tier"]
    if tier == "physics":
        return PhysicsTier(spec)
    if tier == "matrix":
        return MatrixTier(spec)
    if tier == "bank":
        return BankTier(spec)
    raise TierError(f"unknown tier {tier!r} (known: {', '.join(TIERS)})")


def run_unit_timed(tier, unit, variant):
    t0 = time.perf_counter()
    cols = tier.run_unit(unit, variant)
    return cols, time.perf_counter() - t0


def resolve_model_dir(model_dir: str) -> Path:
    """The model folder a bank study uses ("" = the shipped default), checked before work."""
    if model_dir:
        p = Path(model_dir)
    else:
        import perception.default_model as dm

        p = Path(dm.__file__).parent
    if not p.is_dir():
        from perception.model import model_folder_not_found

        raise TierError(model_folder_not_found(p))
    from perception.model import WEIGHTS_NAME, ModelError, check_whole

    try:  # (a swap killed before the weights moved in: name it, not "train one")
        check_whole(p)
    except ModelError as e:
        raise TierError(str(e)) from None
    if not (p / WEIGHTS_NAME).is_file():
        others = sorted(q.name for q in p.glob("*.safetensors")) + sorted(
            q.name for q in p.glob("*.pt"))
        raise TierError(f"model folder {p} has no {WEIGHTS_NAME}"
                        + (f" (it has {', '.join(others)}: the loader reads {WEIGHTS_NAME} only)"
                           if others else "")
                        + "; train one with `ffc-twin perception train`")
    return p

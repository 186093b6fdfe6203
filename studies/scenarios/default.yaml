# The study's setup (Ling et al., "Memory-updated-based Framework for 100% Reliable FFC
# Insertion"): 15-pin 1 mm-pitch FFC, clearance δ = 0.5 mm, 7 regions L3..R3, γ_target = 0.999,
# initial offsets uniform over [P_L - 1.5, P_R + 1.5] mm. Units: SI unless a key says _mm.
# Keys not given here take the dataclass defaults of twin/scenario.py.
Default:
  random_seed: 0
  regions:
    width_mm: 0.5
    n: 3
    # Measured in the twin by `ffc-twin calibrate edges --tol-mm 0.005` (brackets' midpoints
    # -0.4175 / +0.4212 mm; symmetric at their mean, as the geometry is).
    edges_mm: [-0.419, 0.419]
  ffc:
    pins: 15
    pitch: 0.001
    width: 0.016
    thickness: 0.0003
  socket:
    clearance: 0.0005
  memory:
    gamma_target: 0.999
    # Additive smoothing α of the perception counts: 0, as the study. With α = 0 every zero in
    # the counts is a certainty, and one perception error the counts never showed can drive γ
    # to exactly 1 on a wrong status (`ffc-twin reliability analyze --counts
    # perception/default_model/perception_matrix.json --truth-alpha 0.5`: 0.18 % false stops
    # with α = 0 against 3.4e-4 with α = 0.5, at about 0.45 more insertions); set `alpha: 0.5`
    # (or `--alpha 0.5`) for that robustness. The exact analysis in the study report is much
    # slower for α > 0 (no zero prunes a branch).
    alpha: 0.0
  study:
    trials: 100
    offset_margin_mm: 1.5

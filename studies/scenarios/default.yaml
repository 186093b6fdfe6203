# The study's setup (Ling et al., "Memory-updated-based Framework for 100% Reliable FFC
# Insertion"): 15-pin 1 mm-pitch FFC, clearance δ = 0.5 mm, 7 regions L3..R3, γ_target = 0.999,
# initial offsets uniform over [P_L - 1.5, P_R + 1.5] mm. Units: SI unless a key says _mm.
# Keys not given here take the dataclass defaults of twin/scenario.py.
Default:
  random_seed: 0
  regions:
    width_mm: 0.5
    n: 3
    # Measured in the twin by `ffc-twin calibrate edges` (bisection, 0.005 mm).
    edges_mm: [-0.4193, 0.4193]
  ffc:
    pins: 15
    pitch: 0.001
    width: 0.016
    thickness: 0.0003
  socket:
    clearance: 0.0005
  memory:
    gamma_target: 0.999
  study:
    trials: 100
    offset_margin_mm: 1.5

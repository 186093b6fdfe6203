"""Study runners: Monte Carlo reliability studies, reports and benchmarks."""

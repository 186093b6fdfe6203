"""Reliability: the memory module (discrete Bayes filter, Algorithm 1) and its exact analysis."""

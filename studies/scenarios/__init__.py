"""Scenario YAML files shipped with the package (`default.yaml`, `test_scenarios.yaml`)."""

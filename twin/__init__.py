"""ffc-twin: Drake digital twin of tactile FFC insertion (station, sensor, diagrams, CLI)."""

__version__ = "0.1.0"

"""vpsim: simulation-in-the-loop validation harness for UAV view planning."""

__version__ = "0.1.0"

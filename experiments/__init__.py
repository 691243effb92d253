"""The fleetmap CLI, run orchestration, outputs, metrics and the Python API."""

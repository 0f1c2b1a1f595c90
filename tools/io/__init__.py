"""Data I/O below the service: trajectories, camera files, dataset readers, synthetic
sequences, evaluation and drawing.

This layer imports only ``monoslam.filters`` (and third-party packages); the service and
the application modules of ``monoslam.tools`` build on it. ``make lint`` enforces that with
import-linter's layers contract (``pyproject.toml``).
"""

"""Incremental structure from motion: tracks, initialisation, registration, triangulation, bundle adjustment."""

"""Synthetic data with exact ground truth, for tests, benchmarks and ``recon synth``: rendered scenes
(``scenes``), SfM inputs of long camera sequences without images (``tracks``), and where the shared
real datasets are (``datasets``)."""

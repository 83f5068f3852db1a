"""pycolmap's CPU feature extraction and exhaustive matching, as the benchmarks run it."""

from __future__ import annotations

from pathlib import Path


def extract_and_match(database: Path, images: Path, workers: int) -> None:
    import pycolmap

    pycolmap.logging.minloglevel = 2
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = workers
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = workers
    pycolmap.extract_features(str(database), str(images), extraction_options=extraction, device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(str(database), matching_options=matching, device=pycolmap.Device.cpu)

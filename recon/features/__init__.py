"""Features, pair selection, matching and two-view verification (OpenCV; no pycolmap in this path)."""

"""Dataset helpers: locating the shared datasets (``loaders``) and synthetic scenes with exact ground truth (``synthetic``)."""

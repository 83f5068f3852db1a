"""Dataset helpers: locating the shared datasets, ground-truth loaders (see ``loaders``)."""

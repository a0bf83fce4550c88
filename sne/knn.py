"""Placeholder: replaced by the kNN helper (sne.KDTree over _core)."""
class KDTree:  # pragma: no cover
    def __init__(self, *a, **k):
        raise NotImplementedError

"""Healing the reference data (thesis sections 3.5, 6.3, 6.4).

``healing.reduction``: K-means data reduction; ``healing.sweep``: the harsh-maneuver manifold sweep with
Bobier–Gerdes envelope labels; ``healing.executor``: local-process or Dask execution; ``healing.figures``.
"""

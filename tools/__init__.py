"""Tools that make test data, outside the product: the independent CommonRoad log generator of ``data/logs``
(:mod:`tools.commonroad_logs`), bicycle-model logs (:mod:`tools.synthetic`), the solve_ivp two-track model
(:mod:`tools.planar`) and the reduction's synthetic feature table (:mod:`tools.reduction_data`).

They import ``velheal``; nothing in ``velheal`` imports them. Importable from the repository root (the test
suite puts it on ``sys.path``; run a tool as ``python -m tools.NAME``).
"""

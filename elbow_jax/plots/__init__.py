"""Every figure of the project, one module per family: ``training``, ``comparison``, ``sweep``.

Each function takes arrays or dicts already computed and writes one PNG; none
of them runs a simulation.
"""

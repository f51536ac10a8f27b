"""Benchmarks: each module times ours against its reference in one run (`cftrack bench WHAT`).

suite.py is the entry (the registry, machine facts, the table); reference.py holds the NumPy
reference procedures that the benchmarks race and the tests compare against.
"""

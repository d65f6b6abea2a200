"""The study's analysis as pure functions over numpy arrays and DataFrames.

Every random step takes a ``numpy.random.Generator``: the same seed gives the same interval.
"""

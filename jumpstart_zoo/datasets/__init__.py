"""Datasets: Minari access, the offline demo suite, conversion to d3rlpy, BCP's filter."""

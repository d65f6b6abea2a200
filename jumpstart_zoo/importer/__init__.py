"""Importing the JumpStart study's own release (d3rlpy ``.d3`` files + ``all_results.db``)."""

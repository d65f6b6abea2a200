"""The zoo's manifest: schema, validation, storage, queries.

A local zoo keeps it as a Delta Lake table, ``manifests/policies.delta`` (:mod:`.delta`: one
commit per publish, versions as revisions). ``manifests/policies.parquet`` is a plain Parquet
snapshot of that table, rewritten by each compaction (what Parquet readers and ``hf://`` zoos
read), and, in a zoo of an earlier version, the one-file manifest itself (:mod:`.migrate`).
Every file is read bounded and every row validated (:mod:`.store`, :mod:`.validate`).
"""

"""The Parquet manifest: schema, storage, queries."""

"""Artifact folders: files, provenance and model cards."""

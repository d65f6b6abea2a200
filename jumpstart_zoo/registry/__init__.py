"""Zoo roots, the registry, and publishing."""

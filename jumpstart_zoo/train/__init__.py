"""Training entry points that produce run directories."""

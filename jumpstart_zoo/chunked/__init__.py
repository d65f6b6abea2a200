"""Chunked policies (ACT; VQ-BeT and Diffusion Policy to follow) implemented in torch for state
observations: data chunking with episode masks, models, training loop, backend, stateful policy."""

"""Chunked policies implemented in torch for state observations.

ACT, VQ-BeT and Diffusion Policy: data chunking with episode masks (``data``), the models
(``act``, ``vqbet``, ``diffusion``, table in ``base_models``), the training loop (``train``), the
backend (``backend``) and the stateful queue policy (``policy``).
"""

"""Contributions: streamed uploads, our safetensors header check, blobs, the accepting service.

Contributions: streamed uploads with caps, our safetensors header check, content-addressed blobs,
and the service that validates a submission whole before storing it and queueing its evaluation.
"""

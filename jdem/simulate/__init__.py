"""The engine: space and cells, the contact list with per-contact history, walls, particles,
the integrator, steps and chunks under `lax.scan`, and batches of runs under `vmap`.

Imports `jdem.contact` (and the loose helpers) only.
"""

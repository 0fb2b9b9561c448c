"""The mask service: REST API, job queue and shared cache."""

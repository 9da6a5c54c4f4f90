"""Pydantic models of the public JSON contract (filled in by the service issue)."""

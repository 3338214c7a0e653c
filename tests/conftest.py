"""Test-suite settings: property-based tests draw the same examples on every run, so that CI is deterministic."""

from hypothesis import settings

settings.register_profile("craternav", derandomize=True)
settings.load_profile("craternav")

"""Shared test gear (importable as ``helpers.<module>``: tests/conftest.py puts tests/ on
sys.path). Tests import helpers from here rather than executing each other's files."""

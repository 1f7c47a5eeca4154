"""Updating a trained room from a new capture (issue 20): what changed (``change``)."""

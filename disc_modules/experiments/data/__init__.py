"""Demonstration data: collection, import, action chunks and task-grouped sampling."""

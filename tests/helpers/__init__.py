"""Shared test helpers (no tests here): generated data, tiny models, jobs, servers. Fixtures live in conftest.py."""

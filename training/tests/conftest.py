"""The training tests' marker: `slow` as in tests/conftest.py (a test of more than about
20 s; `-m "not slow"` leaves them out, ./scripts/test.sh runs them all)."""


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: test of more than ~20 s (deselect with -m 'not slow')")

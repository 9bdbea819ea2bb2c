"""The test suite (a package, so that ``from tests.support import ...`` works from the repository root)."""

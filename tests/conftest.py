"""Shared pytest fixtures."""
import os

import pytest

SHARED_DATA = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data"))


@pytest.fixture
def shared_data():
    """Path to a set under ../shared/data (real photographs with cameras); skip when absent.

    Usage: `def test_x(shared_data): root = shared_data("sun3d_room")`.
    """
    def get(name: str) -> str:
        path = os.path.join(SHARED_DATA, name)
        if not os.path.isdir(path):
            pytest.skip(f"../shared/data/{name} is not available")
        return path
    return get

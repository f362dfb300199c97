"""Shared pytest fixtures."""

from __future__ import annotations

import pybullet as p
import pytest


@pytest.fixture
def pb_client():
    """A fresh headless pybullet client (p.DIRECT), disconnected after the test."""
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(physicsClientId=cid)

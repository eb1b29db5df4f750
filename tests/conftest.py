"""Fixtures shared across the test files: the kit's pieces (``testkit/``) that a test holds for its duration."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import pytest

from protocol.config import SystemConfig
from protocol.session import open_session
from testkit.loopback import peer_of, private_config, threaded_detector


@pytest.fixture
def loopback_config() -> SystemConfig:
    """A config of its own run id, listening on a free loopback port, no gossip: a test's private network."""
    return private_config()


@pytest.fixture
def peer_session() -> Iterator[Callable[[SystemConfig], Any]]:
    """``peer_session(config)``: a session connected to ``config``'s listener, closed after the test."""
    opened: list[Any] = []

    def connect(config: SystemConfig) -> Any:
        session = open_session(peer_of(config))
        opened.append(session)
        return session

    yield connect
    for session in opened:
        session.close()


@pytest.fixture
def detector_thread() -> Iterator[Callable[..., tuple[SystemConfig, Any]]]:
    """``detector_thread(config, name=None, own_port=False)``: the detector service of ``config``
    in a thread (``testkit.loopback.threaded_detector``), stopped after the test; -> its config and stop event."""
    with ExitStack() as stack:
        yield lambda config, name=None, own_port=False: stack.enter_context(threaded_detector(config, name, own_port))


@pytest.fixture(scope="session")
def tiny_grounding_dino(tmp_path_factory) -> Path:
    """A saved, randomly initialised GroundingDINO of a few layers (``tests/tiny_models.py``): the
    real transformers code path, fast on a CPU; built once for every test file that loads it."""
    pytest.importorskip("transformers")
    from tiny_models import save_tiny_grounding_dino

    return save_tiny_grounding_dino(tmp_path_factory.mktemp("grounding_dino"), tmp_path_factory.mktemp("bert_vocab"))

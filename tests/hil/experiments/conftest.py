"""One local Ray for every experiment test that needs one (test_executor.py, test_tune.py).

Starting Ray costs ~5 s of the 2 CPUs and stopping it ~2 s: the tests share a single instance,
started in this process when a test first asks for it and stopped after the last test that asked
(an idle Ray still takes a few per cent of a CPU, which the real-time tests after it would feel).
The code under test connects to it: ``--executor ray:`` and ``hil tune`` both use a Ray already
initialised in their process as it is (and leave it running), as they do for a notebook's.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator
from pathlib import Path

import pytest

_LAST_USER: list[str] = []
"""The node id of the last test the session runs that uses ``local_ray`` (none: empty)."""


@pytest.fixture(scope="session")
def ray_token(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """Ray's token authentication needs a token: one made for the tests' own loopback Ray (never
    the user's ~/.ray)."""
    path = tmp_path_factory.mktemp("ray") / "auth_token"
    path.write_text(secrets.token_hex(32))
    path.chmod(0o600)
    old = os.environ.get("RAY_AUTH_TOKEN_PATH")
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(path)
    yield path
    if old is None:
        os.environ.pop("RAY_AUTH_TOKEN_PATH", None)
    else:
        os.environ["RAY_AUTH_TOKEN_PATH"] = old


@pytest.fixture(scope="session")
def local_ray(ray_token: Path) -> Iterator[None]:
    """One real Ray for the session (2 CPUs, started in this process, no dashboard), stopped after
    the last test that uses it (:func:`pytest_runtest_teardown`)."""
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=100 * 2**20)
    yield
    ray.shutdown()


@pytest.hookimpl(trylast=True)  # after the other plugins' selection (-k, -m, --deselect)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    users = [item.nodeid for item in items if "local_ray" in getattr(item, "fixturenames", ())]
    _LAST_USER[:] = users[-1:]


@pytest.hookimpl(trylast=True)  # after the test's own fixtures are torn down
def pytest_runtest_teardown(item: pytest.Item, nextitem: pytest.Item | None) -> None:
    if _LAST_USER and item.nodeid == _LAST_USER[0]:
        import ray

        ray.shutdown()  # (the fixture's own shutdown at the session's end is then a no-op)

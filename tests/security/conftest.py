"""The security tests' shared lab: one secured router per credential kind, per test module."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from lab.security import Net, lab


@pytest.fixture(scope="module", params=["mtls", "usrpwd"])
def net(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Net]:
    """A running lab (router, certificates or passwords, ACL) for mTLS, then user/password."""
    with lab(request.param, tmp_path_factory.mktemp(request.param)) as n:
        yield n

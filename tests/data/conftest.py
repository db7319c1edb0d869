"""The library's own tests here turn warnings into errors (as TorchRL's own test suites do), but for
third-party deprecation notices (pyproject.toml's filterwarnings)."""

from pathlib import Path

import pytest

HERE = Path(__file__).parent
# notices of dependencies about how the tests use them on purpose: TorchRL's, for losses whose target
# networks a test updates by hand; Minari's, about the metadata (author, code link) a test dataset leaves out
THIRD_PARTY = ("ignore:No target network updater has been associated:UserWarning", "ignore::UserWarning:minari.*")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if HERE in Path(str(item.fspath)).parents:
            # the last mark wins: errors, then the deprecation notices of the dependencies left as they are
            item.add_marker(pytest.mark.filterwarnings("error"))
            item.add_marker(pytest.mark.filterwarnings("ignore::DeprecationWarning"))
            for message in THIRD_PARTY:
                item.add_marker(pytest.mark.filterwarnings(message))

"""Shared test set-up."""

import csv
import importlib.util
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

# The tests run many tiny tensor operations, for which a second intra-op thread costs more
# than it gives (and oversubscribes a 2-core CI machine).
torch.set_num_threads(1)

CHECKER = Path(__file__).resolve().parents[2] / "shared" / "check_results.py"


def read_csv_rows(path: Path) -> list[dict[str, str]]:
    """The rows of a CSV file as dicts by its header, with the csv module alone (no bumarl):
    the reference tests read a run's CSVs with it. Imported as ``from tests.conftest import
    read_csv_rows`` (``--import-mode=importlib`` puts no test folder on ``sys.path``, so a
    plain ``from conftest import`` fails; pytest registers this module as ``tests.conftest``)."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def files(folder: Path) -> dict[Path, bytes]:
    """Every file under ``folder`` with its bytes (by its path within ``folder``): equal before
    and after a command that must change nothing."""
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def one_thread():
    """One intra-op thread for a module of tiny-tensor tests, whatever an earlier test (a run
    of an experiment sets its own thread count) left: a second thread only adds overhead (10x
    on a busy 2-core machine). Used as ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def contract_problems() -> Callable[[Path], list[str]]:
    """``../shared/check_results.py``'s ``check(out)``: the problems of a run folder."""
    if not CHECKER.is_file():
        pytest.skip("../shared/check_results.py is not present")
    spec = importlib.util.spec_from_file_location("check_results", CHECKER)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.check

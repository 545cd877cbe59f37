import os
import shutil
import signal

import pytest

from tests.builder import VERSION, build_dataset


@pytest.fixture(scope="session")
def dataset(tmp_path_factory):
    """(dataroot, version, truth) of the known-answer nuScenes-format dataset."""
    root = str(tmp_path_factory.mktemp("nuscenes"))
    truth = build_dataset(root)
    return root, VERSION, truth


@pytest.fixture
def copy(dataset, tmp_path):
    """(dataroot, version) of a private copy of the known-answer dataset (its tables and CAN bus), to edit."""
    root, version, _ = dataset
    dst = tmp_path / "ds"
    shutil.copytree(os.path.join(root, version), dst / version)
    shutil.copytree(os.path.join(root, "can_bus"), dst / "can_bus")
    return str(dst), version


@pytest.fixture(scope="session", autouse=True)
def _session_home(tmp_path_factory):
    """The same for module- and session-scoped fixtures (the known-answer Pool, whose load writes the
    CAN bus cache), which are set up before any test's own home: one home for the whole session."""
    if os.environ.get("ACTIVEAD_TEST_KEEP_HOME"):
        yield
        return
    mp = pytest.MonkeyPatch()
    mp.setenv("ACTIVEAD_HOME", str(tmp_path_factory.mktemp("session-home") / "activead-home"))
    yield
    mp.undo()


@pytest.fixture(autouse=True)
def _isolated_home(tmp_path_factory, monkeypatch):
    """Never touch the user's cache: the default pool lives under a per-test ACTIVEAD_HOME, beside the
    test's tmp_path, not in it (a command's caches, such as the CAN bus readings any load of a pool
    writes, are not among the files a test expects in its folder)."""
    if not os.environ.get("ACTIVEAD_TEST_KEEP_HOME"):
        monkeypatch.setenv("ACTIVEAD_HOME", str(tmp_path_factory.mktemp("home") / "activead-home"))  # not made yet


@pytest.fixture(scope="module")
def pool(dataset):
    """The known-answer dataset as a Pool (modules may override this fixture)."""
    from curation.pool import load_nuscenes
    root, version, _ = dataset
    return load_nuscenes(root, version)


@pytest.fixture
def no_hang():
    """Fail the test if it blocks for 60 s, e.g. on a FIFO, instead of hanging the suite (pytest's
    Failed is no Exception, so no ``except OSError`` in the code under test swallows it)."""
    def expired(signum, frame):
        pytest.fail("blocked for 60 s")
    old = signal.signal(signal.SIGALRM, expired)
    signal.alarm(60)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)

import os
import shutil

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


@pytest.fixture(autouse=True)
def _isolated_home(tmp_path, monkeypatch):
    """Never touch the user's cache: the default pool lives under a per-test ACTIVEAD_HOME."""
    if not os.environ.get("ACTIVEAD_TEST_KEEP_HOME"):
        monkeypatch.setenv("ACTIVEAD_HOME", str(tmp_path / "activead-home"))


@pytest.fixture(scope="module")
def pool(dataset):
    """The known-answer dataset as a Pool (modules may override this fixture)."""
    from curation.pool import load_nuscenes
    root, version, _ = dataset
    return load_nuscenes(root, version)

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def data_root() -> Path | None:
    env = os.environ.get("DS_REGISTRATION_DATA")
    root = Path(env) if env else REPO.parent / "shared" / "data"
    return root if root.is_dir() else None


@pytest.fixture
def shared_data() -> Path:
    root = data_root()
    if root is None:
        pytest.skip("benchmark data (../shared/data or $DS_REGISTRATION_DATA) not available")
    return root


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, monkeypatch):
    # Tests never read or write the user's cache.
    monkeypatch.setenv("DS_REGISTRATION_CACHE", str(tmp_path / "cache"))


@pytest.fixture(scope="session")
def symmetric_body():
    """The shipped CC0 body (left-right symmetric in x): vertices, faces, each vertex's mirror vertex, sqrt(area)."""
    import scipy.spatial

    from ds_registration.assets.template import load_human_template

    template = load_human_template()
    v, f = np.asarray(template.vertices, dtype=np.float64), np.asarray(template.faces)
    mirror = scipy.spatial.cKDTree(v).query(v * np.array([-1.0, 1.0, 1.0]))[1]
    scale = np.sqrt(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())
    return v, f, mirror, scale


@pytest.fixture
def blob_mesh():
    from ds_registration.evaluation.synthetic import blob

    return blob(4, seed=0)


# A small configuration for generated meshes of a few thousand vertices.
SMALL = {
    "preprocess": {"num_eigenpairs": 130},
    "features": {"num_eigenpairs": 100},
    "refinement": {"k_max": 120, "levels": 20},
}


def mean_euclidean_error(v_target, predicted, truth):
    scale = np.sqrt(_area(*v_target))
    return float(np.linalg.norm(v_target[0][predicted] - v_target[0][truth], axis=1).mean() / scale)


def _area(v, f):
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()

import numpy as np
import pytest

from conftest import SMALL
from ds_registration import preprocess
from ds_registration.evaluation import synthetic
from ds_registration.geometry.preprocess import _cache_path


@pytest.fixture
def mesh():
    return synthetic.blob(3, seed=2)  # 642 vertices


CONFIG = {"preprocess": {"num_eigenpairs": 60}, "features": {"num_eigenpairs": 50}, "refinement": {"k_max": 50}}


def test_outputs_and_their_invariants(mesh, tmp_path):
    p = preprocess(mesh, CONFIG, cache=tmp_path)
    n = len(mesh[0])
    assert p.evals.shape == (60,) and p.evecs.shape == (n, 60) and p.mass.shape == (n,) and p.shot.shape == (n, 352)
    assert p.shape.area == pytest.approx(0.44)
    assert abs(p.evals[0]) < 1e-8 and np.all(np.diff(p.evals) >= -1e-9)
    gram = p.evecs.T @ (p.mass[:, None] * p.evecs)
    np.testing.assert_allclose(gram, np.eye(60), atol=1e-8)
    np.testing.assert_allclose(p.transform.inverse(p.vertices), mesh[0], atol=1e-9)


def test_cache_hit_is_identical_and_keyed_by_parameters(mesh, tmp_path):
    first = preprocess(mesh, CONFIG, cache=tmp_path)
    second = preprocess(mesh, CONFIG, cache=tmp_path)
    assert not first.cache_hit and second.cache_hit
    for name in ("evals", "evecs", "mass", "shot"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    other = preprocess(mesh, {**CONFIG, "preprocess": {"num_eigenpairs": 60, "shot_radius": 0.08}}, cache=tmp_path)
    assert not other.cache_hit and other.key != first.key
    moved = (mesh[0] + 1e-9, mesh[1])
    assert preprocess(moved, CONFIG, cache=tmp_path).key != first.key


def test_scale_and_translation_do_not_change_the_result(mesh, tmp_path):
    a = preprocess(mesh, CONFIG, cache=False)
    b = preprocess((mesh[0] * 3.0 + 7.0, mesh[1]), CONFIG, cache=False)
    np.testing.assert_allclose(a.evals, b.evals, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-9)


@pytest.mark.parametrize("damage", ["garbage", "truncate", "wrong_shape"])
def test_corrupt_or_stale_cache_is_recomputed(mesh, tmp_path, damage, caplog):
    first = preprocess(mesh, CONFIG, cache=tmp_path)
    path = _cache_path(tmp_path, first.key)
    if damage == "garbage":
        path.write_bytes(b"\x00not an npz")
    elif damage == "truncate":
        path.write_bytes(path.read_bytes()[:1000])
    else:
        data = dict(np.load(path))
        data["evecs"] = data["evecs"][:, :10]
        np.savez(path, **data)
    again = preprocess(mesh, CONFIG, cache=tmp_path)
    assert not again.cache_hit
    np.testing.assert_allclose(again.evals, first.evals)
    assert "recomputing" in caplog.text
    assert preprocess(mesh, CONFIG, cache=tmp_path).cache_hit  # repaired


def test_unwritable_cache_does_not_fail(mesh, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    p = preprocess(mesh, CONFIG, cache=blocker / "sub")
    assert p.evals.shape == (60,)


def test_cache_keeps_to_its_size_limit_by_last_use(mesh, tmp_path):
    """Past cache.max_gigabytes the least recently used entries go (a hit renews an entry), the entry just written
    stays, and files that are not preprocessing entries are left alone."""
    import os

    from ds_registration import ConfigError, load_config

    other = tmp_path / "scape_remeshed"
    other.mkdir()
    (other / "keep.npz").write_bytes(b"x" * 10)
    shapes = [(mesh[0] * s, mesh[1]) for s in (1.0, 1.1, 1.2)]  # a scale changes nothing but the key
    first = preprocess(shapes[0], CONFIG, cache=tmp_path)
    size = _cache_path(tmp_path, first.key).stat().st_size
    limited = {**CONFIG, "cache": {"max_gigabytes": 2.5 * size / 1e9}}
    second = preprocess(shapes[1], limited, cache=tmp_path)
    for path, age in ((_cache_path(tmp_path, first.key), 200), (_cache_path(tmp_path, second.key), 100)):
        os.utime(path, (path.stat().st_atime - age, path.stat().st_mtime - age))
    assert preprocess(shapes[0], limited, cache=tmp_path).cache_hit  # now the most recently used
    third = preprocess(shapes[2], limited, cache=tmp_path)
    assert _cache_path(tmp_path, first.key).is_file() and _cache_path(tmp_path, third.key).is_file()
    assert not _cache_path(tmp_path, second.key).exists()
    assert (other / "keep.npz").is_file()
    tiny = {**CONFIG, "cache": {"max_gigabytes": 1e-12}}
    newest = preprocess((mesh[0] * 1.3, mesh[1]), tiny, cache=tmp_path)
    assert [p.name for p in tmp_path.glob("??/*.npz")] == [_cache_path(tmp_path, newest.key).name]
    with pytest.raises(ConfigError, match="max_gigabytes"):
        load_config({"cache": {"max_gigabytes": -1}})


def test_too_few_vertices_named(tmp_path):
    with pytest.raises(ValueError, match="num_eigenpairs"):
        preprocess(synthetic.blob(1), CONFIG, cache=False)


def test_cache_location_from_environment(mesh, tmp_path, monkeypatch):
    monkeypatch.setenv("DS_REGISTRATION_CACHE", str(tmp_path / "envcache"))
    p = preprocess(mesh, CONFIG)
    assert _cache_path(tmp_path / "envcache", p.key).exists()


def test_faust_shape_preprocessing(shared_data, tmp_path):
    from ds_registration.geometry.io import read_mesh

    v, f = read_mesh(shared_data / "FAUST_r" / "off" / "tr_reg_080.off")
    p = preprocess((v, f), None, cache=tmp_path)
    assert p.evecs.shape == (len(v), 510)
    # Weyl's law in the textbook convention: lambda_k ~ 4 pi k / area.
    assert 0.6 < p.evals[200] / (4 * np.pi * 200 / 0.44) < 1.4

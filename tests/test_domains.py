"""weights="auto": the shipped set is picked by the shapes' Laplacian spectra (matching.domains)."""

import numpy as np
import pytest

from ds_registration.matching.domains import (SIGNATURE_SIZE, WeightsDomain, choose_weights, load_domains,
                                              mesh_signature, spectral_signature)


def _domain(name, centre, limit=1.5):
    return WeightsDomain(name, np.full(SIGNATURE_SIZE, float(centre)), np.eye(SIGNATURE_SIZE) * 0.01, limit)


def test_the_rule_takes_the_domain_of_both_shapes_else_the_human_set():
    domains = (_domain("human", 0.0), _domain("animals", 1.0))
    human, animal, neither = np.full(SIGNATURE_SIZE, 0.05), np.full(SIGNATURE_SIZE, 0.95), np.full(SIGNATURE_SIZE, 5.0)
    assert choose_weights(animal, animal, domains).weights == "animals"
    assert choose_weights(human, human, domains).weights == "human"
    assert choose_weights(animal, human, domains).weights == "human"
    assert choose_weights(neither, animal, domains).weights == "human"  # e.g. a partial scan of an animal
    choice = choose_weights(neither, neither, domains)
    assert choice.weights == "human" and choice.belongs == (None, None) and choice.placement == ("none", "none")
    assert choice.figures()["weights_domain"]["distances"]["source"]["human"] > 1.5


def test_a_shape_just_outside_one_domain_and_far_from_the_others_leans_to_it():
    # relative distances (d / limit): "leaning" lies 1.5x outside the animal domain and 8x outside the human one
    domains = (_domain("human", 0.0), _domain("animals", 1.0))
    leaning, animal = np.full(SIGNATURE_SIZE, 1.225), np.full(SIGNATURE_SIZE, 0.95)
    choice = choose_weights(leaning, animal, domains)
    assert choice.weights == "animals" and choice.placement == ("leaning", "inside")
    assert choice.figures()["weights_domain"]["placement"] == {"source": "leaning", "target": "inside"}
    assert choose_weights(leaning, leaning, domains).weights == "animals"
    # with a wider human domain, "between" lies 1.25x outside it and 1.67x outside the animal one: no lean
    between, wide = np.full(SIGNATURE_SIZE, 0.75), (_domain("human", 0.0, limit=6.0), _domain("animals", 1.0))
    assert choose_weights(between, between, wide).placement == ("none", "none")
    assert choose_weights(leaning, leaning, wide).weights == "human"  # 2.04 vs 1.5: not nearer by the factor
    too_far = np.full(SIGNATURE_SIZE, 1.4)  # 2.7x outside the animal domain: beyond the reach
    assert choose_weights(too_far, too_far, domains).weights == "human"


def test_a_signature_needs_enough_eigenvalues_and_ignores_scale():
    with pytest.raises(ValueError, match="needs 21 eigenvalues"):
        spectral_signature(np.arange(10.0), 1.0)
    evals = np.r_[0.0, np.arange(1.0, 30.0)]
    assert np.allclose(spectral_signature(evals, 2.0), spectral_signature(evals * 4.0, 0.5))


def test_the_shipped_body_is_a_person_in_any_pose_scale_and_meshing():
    from ds_registration.assets.template import load_human_template, pose_template
    from ds_registration.evaluation.synthetic import blob, random_rotation
    from ds_registration.geometry.remesh import remesh

    body = load_human_template()
    human = {d.name: d for d in load_domains()}["human"]
    rest = mesh_signature(body.vertices, body.faces)
    moved = mesh_signature(3.7 * body.vertices @ random_rotation(1).T + 1.0, body.faces)
    assert np.allclose(rest, moved, atol=1e-8)  # rigid motion and scale do not change it
    posed = [mesh_signature(pose_template(body, seed=s), body.faces) for s in (1, 2)]
    remeshed = mesh_signature(*remesh(pose_template(body, seed=5), body.faces, 2500))
    for signature in posed + [remeshed]:
        assert human.distance(signature) < human.limit
        assert choose_weights(signature, signature).weights == "human"
    lump = mesh_signature(*blob(4, seed=0))  # a generated blob: in no domain, 1.7x nearer to the animal one
    choice = choose_weights(lump, lump)
    assert choice.placement == ("leaning", "leaning") and choice.weights == "animals"
    assert choose_weights(lump, rest).weights == "human"  # a lump scanned onto the person: no shared domain


@pytest.mark.data
def test_people_and_quadrupeds_of_the_benchmarks_get_their_own_weights(shared_data):
    from ds_registration.evaluation.datasets import FaustR, FolderCollection

    faust, smal = FaustR(shared_data), FolderCollection(shared_data / "SMAL_r_train" / "off_gz")
    people = [mesh_signature(*map(np.asarray, faust.shape(i))) for i in (80, 91, 99)]  # test shapes: not in the domain
    animals = [mesh_signature(*smal.shape(smal.index(n))) for n in ("lion3", "hippo5", "dog_alph", "muybridge_014_01")]
    assert all(choose_weights(p, q).weights == "human" for p in people for q in people)
    assert all(choose_weights(a, b).weights == "animals" for a in animals for b in animals)
    from ds_registration.evaluation.synthetic import graded_remesh
    from ds_registration.geometry.remesh import remesh

    lion = smal.shape(smal.index("lion3"))  # other meshings of an animal stay inside (measured 0.65-0.87)
    for other in (graded_remesh(*lion, seed=1), remesh(*lion, 1500)):
        assert choose_weights(mesh_signature(*other), animals[0]).placement == ("inside", "inside")


def _spot(shared_data):
    from ds_registration.geometry.io import read_mesh

    path = shared_data / "misc_meshes" / "spot.obj"
    if not path.exists():
        pytest.skip(f"{path} is absent")
    return read_mesh(path)


@pytest.mark.data
@pytest.mark.slow
def test_a_cartoon_cow_leans_to_the_animal_weights_and_registers_with_them(shared_data):
    """Spot (Keenan Crane, CC0) lies just outside the animal domain; bent, remeshed and turned onto itself, `auto` takes
    the animal set (measured 2.0 x100 on this pair; the human set turns the body: 43.9, flagged)."""
    import ds_registration as dsr
    from ds_registration.evaluation.synthetic import bend, random_rotation
    from ds_registration.geometry.remesh import remesh, transfer_map

    v, f = _spot(shared_data)
    sv, sf = remesh(v, f, 5000, seed=0)
    bent = bend(v, 0.5, 0)
    tv, tf = remesh(bent, f, 5000, seed=100)
    result = dsr.registration_deep_shells((sv @ random_rotation(0).T, sf), (tv, tf))
    assert result.quality.figures["weights"] == "animals"
    assert result.quality.figures["weights_domain"]["placement"]["source"] == "leaning"
    truth, found = tv[transfer_map(bent, tv, tf)], tv[np.asarray(result.source_to_target)[transfer_map(v, sv, sf)]]
    error = 100 * np.linalg.norm(found - truth, axis=1).mean() / np.sqrt(dsr.Shape(tv, tf).area)
    assert error < 4.0 and result.quality.ok


@pytest.mark.data
@pytest.mark.slow
def test_auto_registers_an_animal_pair_with_the_animal_weights(shared_data):
    import ds_registration as dsr
    from ds_registration.evaluation import metrics
    from ds_registration.evaluation.datasets import FolderCollection
    from ds_registration.evaluation.synthetic import random_rotation

    smal = FolderCollection(shared_data / "SMAL_r_train" / "off_gz")
    a, b = smal.index("cow_alph"), smal.index("Davis_cow_00000")
    (va, fa), (vb, fb) = smal.shape(a), smal.shape(b)
    result = dsr.registration_deep_shells((va @ random_rotation(3).T, fa), (vb, fb))
    assert result.quality.figures["weights"] == "animals"
    assert result.quality.figures["weights_domain"]["source"] == "animals"
    error = 100 * metrics.geodesic_error(vb, fb, np.asarray(result.source_to_target)[smal.gt(a)], smal.gt(b)).mean()
    assert error < 3.0 and result.quality.ok  # measured 1.6 unrotated (MODEL_CARD_animals.md)


def test_a_broken_domains_file_is_named(tmp_path):
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json: not a readable weights-domains file"):
        load_domains(tmp_path / "bad.json")
    (tmp_path / "old.json").write_text('{"signature_size": 12, "domains": {}}')
    with pytest.raises(ValueError, match="signature size 12"):
        load_domains(tmp_path / "old.json")

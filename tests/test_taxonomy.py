"""The taxonomy against the paper's Appendix A, its embeddings and membership."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from bevbuild.cli import main
from bevbuild.taxonomy import Taxonomy, embed_texts, load_sentence_model

# Appendix A, Table A1, transcribed row by row (level 1, level 2, level 3), ids 0..28.
APPENDIX_A = [
    ("unlabeled", "unlabeled", "unlabeled"),
    ("road", "drivable", "static"),
    ("side walk", "ground", "static"),
    ("building", "construction", "static"),
    ("wall", "construction", "static"),
    ("fence", "structural", "static"),
    ("pole", "structural", "static"),
    ("traffic light", "traffic information", "static"),
    ("traffic sign", "traffic information", "static"),
    ("vegetation", "plant", "static"),
    ("terrain", "ground", "static"),
    ("sky", "sky", "sky"),
    ("pedestrian", "person", "dynamic"),
    ("rider", "person", "dynamic"),
    ("car", "vehicle", "dynamic"),
    ("truck", "vehicle", "dynamic"),
    ("bus", "vehicle", "dynamic"),
    ("train", "vehicle", "dynamic"),
    ("motorcycle", "vehicle", "dynamic"),
    ("bicycle", "vehicle", "dynamic"),
    ("static", "static", "static"),
    ("dynamic", "dynamic", "dynamic"),
    ("other", "other", "other"),
    ("water", "fluid", "dynamic"),
    ("road marking", "road", "drivable"),
    ("ground", "static", "static"),
    ("bridge", "construction", "static"),
    ("rail track", "metal", "static"),
    ("guard rail", "structural", "static"),
]

# The paper's Appendix A, carried verbatim so the check runs in a clean clone.
APPENDIX_A_TEXT = Path(__file__).parent / "data" / "paper_appendix_a.txt"


@pytest.fixture(scope="module")
def carla() -> Taxonomy:
    return Taxonomy.load("carla")


def test_carla_equals_appendix_a(carla):
    assert [c.id for c in carla.classes] == list(range(29))
    assert [c.levels for c in carla.classes] == APPENDIX_A


def test_transcription_matches_paper_text():
    section = APPENDIX_A_TEXT.read_text()
    rows = re.findall(
        r"^\| *([a-z][a-z ]*?) *\| *([a-z][a-z ]*?) *\| *([a-z][a-z ]*?) *\|$", section, flags=re.M
    )
    rows = [r for r in rows if r[0] != "level"]
    assert rows == APPENDIX_A


def test_class_embeddings_are_unit_compositional_means(carla):
    table = carla.embedding_table
    assert table.shape == (29, 384)
    np.testing.assert_allclose(np.linalg.norm(table, axis=1), 1.0, atol=1e-6)
    # h* of road = normalise(e_road + e_drivable + e_static), computed here from the terms.
    e = [carla.term_embedding(t) for t in ("road", "drivable", "static")]
    h = np.sum(e, axis=0)
    np.testing.assert_allclose(table[1], h / np.linalg.norm(h), atol=1e-6)


def test_membership_of_overlapping_terms(carla):
    names = lambda mask: {carla.classes[i].name for i in np.flatnonzero(mask)}  # noqa: E731
    assert names(carla.membership("road")) == {"road", "road marking"}
    assert names(carla.membership("drivable")) == {"road", "road marking"}
    assert names(carla.membership("road marking")) == {"road marking"}
    assert names(carla.membership("sidewalk")) == {"sidewalk"}  # Appendix A: "side walk"
    assert "car" in names(carla.membership("dynamic"))
    assert "road" not in names(carla.membership("dynamic"))
    assert carla.membership("static").sum() == 15
    assert not carla.membership("zebra crossing").any()


def test_semantickitti_shares_query_terms(carla):
    kitti = Taxonomy.load("semantickitti")
    by_name = {c.name: c.levels for c in kitti.classes}
    assert by_name["car"] == ("car", "vehicle", "dynamic")
    assert by_name["lane-marking"] == ("road marking", "road", "drivable")
    for q in ("road", "road marking", "sidewalk", "vegetation", "static", "drivable", "dynamic"):
        assert kitti.membership(q).any(), q
    # Same terms, same embeddings in both shipped tables (same model).
    np.testing.assert_allclose(
        kitti.term_embedding("road"), carla.term_embedding("road"), atol=1e-6
    )
    assert kitti.index_of(np.array([40, 60, 7, 252])).tolist()[:2] == [
        kitti.names.index("road"),
        kitti.names.index("lane-marking"),
    ]
    assert kitti.index_of(np.array([7]))[0] == -1


def test_shipped_embeddings_reproduce_with_packaged_model(carla):
    st = load_sentence_model("all-MiniLM-L6-v2")
    for tax in (carla, Taxonomy.load("semantickitti")):
        terms = tax.terms()
        fresh = embed_texts(terms, st_model=st)
        shipped = np.stack([tax.term_embedding(t) for t in terms])
        np.testing.assert_allclose(fresh, shipped, atol=1e-5)


def test_taxonomy_show_json(capsys):
    import json

    assert main(["taxonomy", "show", "carla", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[24] == {"id": 24, "name": "road marking", "levels": list(APPENDIX_A[24])}


def test_taxonomy_query_ranks_the_term_first(capsys):
    assert main(["taxonomy", "query", "vegetation"]) == 0
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if "│" in ln and "cos" not in ln]
    assert "vegetation" in lines[0]


def test_taxonomy_embed_writes_loadable_npz(tmp_path):
    out = tmp_path / "carla.npz"
    assert main(["taxonomy", "embed", "carla", "--out", str(out)]) == 0
    tax = Taxonomy.load("carla", embeddings=out)
    np.testing.assert_allclose(
        tax.embedding_table, Taxonomy.load("carla").embedding_table, atol=1e-5
    )


def test_unknown_taxonomy_is_one_line_error(capsys):
    assert main(["taxonomy", "show", "nope"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: nope: no such taxonomy") and err.count("\n") == 1

"""Issue 10's in-domain false refusals: the consistency check's faint-areola rule.

A phantom whose areola is faint (darkest blob below ``min_blob_contrast``) on a table of its own
colour failed the body test (colour contrast dome vs table ring) although its faint blob lay on
the depth's apex (A_258: 18.9 grey levels 5.1 mm from the apex, body 0.115; D_001: 14.6, 3.7 mm,
0.113). A faint blob within ``faint_offset`` of the apex now confirms the pair; one further away
still goes to the body test."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from deepmp_edge.planning.config import ConsistencyConfig
from deepmp_edge.planning.consistency import Consistency


def _faint(candidate_offset, body=0.05, blob=15.0):
    return Consistency(None, np.array([320.0, 240.0]), None, blob, body, 1.3, candidate_offset)


def test_a_faint_blob_at_the_apex_confirms_a_low_contrast_phantom():
    cfg = ConsistencyConfig()
    assert cfg.faint_offset < cfg.max_nipple_offset
    assert _faint(0.004).consistent(cfg)
    assert not _faint(0.004).consistent(replace(cfg, faint_offset=0.003))


def test_a_faint_blob_off_the_apex_still_needs_the_body_contrast():
    cfg = ConsistencyConfig()
    assert not _faint(0.010).consistent(cfg)  # a faint blob elsewhere: the body test decides
    assert _faint(0.010, body=cfg.min_body_contrast + 0.01).consistent(cfg)
    assert not _faint(None).consistent(cfg)


def test_a_strong_blob_off_the_apex_is_refused_whatever_the_faint_rule():
    cfg = ConsistencyConfig()
    strong = Consistency(np.array([300.0, 250.0]), np.array([320.0, 240.0]), 0.03, 25.0, 2.0, 1.3, 0.03)
    assert not strong.consistent(cfg)


def _off_apex(contrast, chroma, body):
    return Consistency(np.array([300.0, 250.0]), np.array([320.0, 240.0]), 0.03, contrast, body, 1.3, 0.03, blob_chroma=chroma)


def test_a_weak_off_apex_blob_of_the_skins_own_hue_is_shading_not_an_areola():
    """Rim and mottling blobs of areola-free phantoms (A_112, A_166, B_040 of seed 81001, A_284,
    D_011: 20-23 grey levels, chromaticity contrast 0.08-1.03) no longer refuse the pair; the body
    test decides. Another scene's areola (stronger, or of another hue) still refuses."""
    cfg = ConsistencyConfig()
    assert _off_apex(22.0, 0.5, body=0.8).shading(cfg) and _off_apex(22.0, 0.5, body=0.8).consistent(cfg)
    assert not _off_apex(22.0, 0.5, body=0.05).consistent(cfg)  # shading, but the image shows no phantom there
    assert not _off_apex(22.0, 2.0, body=0.8).consistent(cfg)  # another hue: an areola
    assert not _off_apex(30.0, 0.5, body=0.8).consistent(cfg)  # too strong for shading


def test_chroma_contrast_ignores_a_shadow_and_sees_a_change_of_hue():
    from deepmp_edge.planning.consistency import _chroma_contrast

    rng = np.random.default_rng(3)
    skin = np.clip(np.array([210.0, 160.0, 130.0]) + rng.normal(0, 2, (100, 100, 3)), 0, 255)
    vv, uu = np.mgrid[0:100, 0:100]
    disc = (uu - 50) ** 2 + (vv - 50) ** 2 <= 49
    shade, areola = skin.copy(), skin.copy()
    shade[disc] *= 0.8
    areola[disc] = (150, 90, 80)
    assert _chroma_contrast(shade.astype(np.uint8), 50, 50) < 0.5
    assert _chroma_contrast(areola.astype(np.uint8), 50, 50) > 3.0
